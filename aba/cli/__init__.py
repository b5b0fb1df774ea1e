"""The ``aba`` command line (:mod:`.main`); measurement commands come from installed plugins."""
