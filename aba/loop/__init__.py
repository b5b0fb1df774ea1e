"""The ABA control loop: one episode through the services (:mod:`.rollout`), the intervention on
OOD steps (:mod:`.intervention`) and the episode's settings and record (:mod:`.episode`)."""
