"""The training runtime every method family shares.

A method family contributes its per-seed device programs as a ``config.Programs`` (pure
functions of the static ``config.Setup``): the initial run state, one chunk of training
(collection and updates), optionally a prefill. Everything else is here and identical for every
method, one concern a module:

- ``config``: ``RunConfig``, ``Programs``, ``Setup`` and the ``RunState``/``Agent`` protocols;
- ``seeds``: the seed axis (``jax.vmap``, or the unbatched function for one seed) and its
  sharding over devices;
- ``chunk``: counters, the loop over a traced number of iterations, the jitted chunk and prefill;
- ``evaluation``: the deployed policy's evaluation rollout and the videos;
- ``compilation``: ahead-of-time compiles in threads and the device-memory plan;
- ``host_loop``: ``train``, which starts or resumes a run and logs, evaluates and checkpoints
  between chunks (no host sync inside a chunk);
- ``signals``: stopping at a chunk boundary on SIGINT or SIGTERM;
- ``checkpoint``, ``logger``, ``distributed``: orbax checkpoints with exact resume, metrics and
  videos, meshes and multi-host runs;
- ``tracking``: where a run came from (``launches.jsonl``), TensorBoard text and GIFs, and the
  optional Weights & Biases sink the logger feeds.

The DreamerV3 presets bring their programs from ``scaffolder_jax.dreamer.programs``, the model-free
baselines from ``scaffolder_jax.ppo.programs``.
"""
