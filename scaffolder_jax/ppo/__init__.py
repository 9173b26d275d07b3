"""The model-free baselines AAC and RMA+ (PPO): ``config``, ``agent`` (networks, act, update) and
``programs`` (collection and update on top of ``scaffolder_jax.runtime``).
"""
