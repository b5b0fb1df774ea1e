"""Shared domain data (imported as ``aba_domain``): the object and condition catalogue, the seed
splits, the method registry, the replay buffer and the ID-side formats (embedding bank, plan
bank, mask index, OOD calibration) that the services and the loop read."""
