"""The DreamerV3 family: Scaffolder, DreamerV3 and the privileged-sensing baselines and ablations.

``config`` (sizes and method presets as data), ``rssm``, ``world_model``, ``behavior`` (actors,
critics, λ-returns), ``imagine`` (plain and nested latent imagination), ``agent`` (init, act,
update), ``replay`` (the device ring buffer), ``programs`` (the Dreamer chunk on top of
``scaffolder_jax.runtime``) and ``td_lambda`` (the TD(λ) analysis of the two λ-returns).
"""
