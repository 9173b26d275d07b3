"""Where one ``Agent.update``'s matmul FLOPs go: the world models, each actor step, the rest.

    python -m benchmarks.update_flops --env=blind_cube --method=scaffolder,dreamerv3 \
        --size=large [--train_ratio=16] [--num_envs=256] [--out DIR]

Analytic counts (``benchmarks.flops``: every ``dot_general`` and convolution of the program as
written, forwards and backwards), read off jaxprs traced at abstract shapes: nothing is compiled
or run, so this works on any machine in seconds. Pieces, as ``Agent.update`` runs them:

- ``world_models``: the world-model loss and its gradient (both models for dual methods);
- ``actor``: the target actor's step: its imagination (nested latent imagination for scaffolder,
  plain imagination otherwise), returns, loss and gradient;
- ``explore_actor``: pi+'s step in the scaffolded world model (methods with pi+);
- ``rest``: the update less those (critic steps, optimisers, heads evaluated for the critics).

Dividing a measured updates/s into ``update`` says how many TFLOP/s the card sustained; the
ratio of two methods' totals is what their per-update cost ratio would be if both were bound by
matmul throughput. Records (``bench: update_flops``) go to ``<out>/<date>-<card>.jsonl`` when
``--out`` is given; a markdown table is printed.
"""

from __future__ import annotations

import argparse
import functools
import sys

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from benchmarks.flops import count_flops
from benchmarks.throughput import experiment_argv, replay_batch_shape

COLUMNS = ["env", "method", "size", "update_gflop", "world_models_gflop", "actor_gflop",
           "explore_actor_gflop", "rest_gflop"]


def parse(argv):
    parser = argparse.ArgumentParser(prog="python -m benchmarks.update_flops",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="blind_cube")
    parser.add_argument("--method", default="scaffolder,dreamerv3", help="comma list")
    parser.add_argument("--size", default=None, help="model size (default: the task's)")
    parser.add_argument("--train_ratio", type=float, default=None)
    parser.add_argument("--num_envs", type=int, default=None)
    parser.add_argument("--configs", default="", help="config blocks, e.g. debug")
    parser.add_argument("--out", default=None, help="folder for the JSONL record (optional)")
    parser.set_defaults(chunk_steps=None)   # for throughput.experiment_argv: chunks don't matter
    return parser.parse_known_args(argv)


def update_pieces(setup) -> dict:
    """GFLOP of one update of one seed and of its pieces (see the module docstring)."""
    from scaffolder_jax import dists
    from scaffolder_jax.dreamer.actor_losses import explore_actor_loss, target_actor_loss
    from scaffolder_jax.dreamer.update import flatten_starts, nest_noise
    from scaffolder_jax.runtime.seeds import abstract_run_state

    agent = setup.agent
    one = common.first_seed_shapes(abstract_run_state(setup))
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    batch = replay_batch_shape(setup, one.replay, key)
    data = jax.eval_shape(agent.preprocess, batch)
    noise_shapes = agent.update_noise_shapes(*data["is_first"].shape)
    noise = jax.eval_shape(
        lambda k: nest_noise(dists.uniform_noise(k, noise_shapes)), key)
    terminal = jax.ShapeDtypeStruct((int(np.prod(data["is_terminal"].shape)),),
                                    data["is_terminal"].dtype)

    def world_models(params, data, noise):
        models = {k: params[k] for k in ("wm", "full_wm") if k in params}
        return jax.value_and_grad(agent.model_loss, has_aux=True)(
            models, data, None, [noise["post"], noise["full_post"]])

    (_, (aux, _)), _ = jax.eval_shape(world_models, one.agent.params, data, noise)
    starts = jax.eval_shape(flatten_starts, aux)

    def actor_step(loss, name, noise_key):
        def step(params, starts, terminal, noise, retnorm):
            def fn(actor_params):
                return loss(actor_params, params, starts, terminal, retnorm[name],
                            noise[noise_key])
            return jax.value_and_grad(fn, has_aux=True)(params[name])
        return count_flops(step, one.agent.params, starts, terminal, noise, one.agent.retnorm)

    pieces = {
        "update": count_flops(lambda s, b, k: agent.update(s, b, k, 0), one.agent, batch, key),
        "world_models": count_flops(world_models, one.agent.params, data, noise),
        "actor": actor_step(functools.partial(target_actor_loss, agent), "actor", "imag"),
        "explore_actor": (actor_step(functools.partial(explore_actor_loss, agent), "full_actor",
                                      "full_imag")
                          if agent.has_explore_policy else 0.0),
    }
    pieces["rest"] = pieces["update"] - pieces["world_models"] - pieces["actor"] \
        - pieces["explore_actor"]
    return {f"{name}_gflop": value / 1e9 for name, value in pieces.items()}


def main(argv=None) -> int:
    from experiments import experiment as experiment_lib

    args, extra = parse(sys.argv[1:] if argv is None else argv)
    records = []
    for method in [m.strip() for m in args.method.split(",") if m.strip()]:
        experiment = experiment_lib.parse_args(experiment_argv(args, method, args.size, args.train_ratio,
                                                        1, args.num_envs, extra))
        setup = experiment_lib.build(experiment)
        record = {"date": common.utc_date(), "card": common.card_name(),
                  "bench": "update_flops", "env": args.env, "method": method,
                  "size": experiment.size, **update_pieces(setup),
                  "command": common.command_line(), "git_sha": common.git_sha()}
        if args.out:
            common.append_record(record, common.results_path(args.out))
        records.append(record)
    print(common.markdown_table(records, COLUMNS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
