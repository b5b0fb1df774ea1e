"""``aba bench stack``: the whole loop measured in one process, on the embedded hub and through
``zenohd`` (see :mod:`.command`)."""
