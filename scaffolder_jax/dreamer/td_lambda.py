"""The TD(λ) accuracy analysis of the paper: how close π⁻'s λ-return estimates come to its true
return on real states.

From real episodes of π⁻ (``collect_episodes``), for every step t of an episode that ended
within the collection:

- G_t, the Monte-Carlo return Σ_k γ^k r_{t+1+k} to the episode's end (``monte_carlo_returns``);
- R⁺_0, Scaffolder's λ-return: Nested Latent Imagination of π⁻ from (s⁻_t, s⁺_t) with R⁺, C⁺ and
  the critic v(s⁻, s⁺) (``imagine.imagine_nested``);
- R⁻_0, the target λ-return, DreamerV3's way: imagination of π⁻ in the target WM from s⁻_t with
  R⁻, C⁻ and the probe critic on s⁻ alone (``ProbedAgent``, what ``agent.make_agent`` builds
  with ``AgentConfig.td_probe``).

``summarize`` turns them into mean absolute errors and advantage = MAE(R⁻) − MAE(R⁺) (positive:
the scaffolded estimate is closer). Every function is pure and jittable; ``make_analysis``
compiles the whole of it for a batch of seeds.

Both estimates sample as training does (posterior latents while acting, prior latents, NLI's
target posteriors and π⁻'s actions in imagination), from a fixed key per seed and step
(``analysis_keys``), and read the online critics, as the actor loss's returns do.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from jax.flatten_util import ravel_pytree

from envs_mjx import core
from scaffolder_jax import dists
from scaffolder_jax.dreamer.agent import Agent
from scaffolder_jax.dreamer.behavior import TARGET_STATE, Critic, input_size, lambda_returns
from scaffolder_jax.dreamer.config import validate_td_probe
from scaffolder_jax.dreamer.imagine import (imagine, imagine_nested, imagine_noise_shapes,
                                            nested_noise_shapes)
from scaffolder_jax.dreamer.update import phase
from scaffolder_jax.dreamer.world_model import compute_dtype

f32 = jnp.float32
sg = jax.lax.stop_gradient

# Folded into each seed's key (then the env step is): the analysis draws numbers of its own,
# apart from training's and evaluation's (eval_keys folds in 0x5EED).
ANALYSIS_TAG = 0x7D1C
ESTIMATES = ("scaffolded", "target")
# Folded into the update key for the probe critic's rollout noise. A key of its own, not a new
# name in the update's one draw, because every other network must train exactly as without the
# probe: a longer draw keeps the numbers of a shorter one only under jax_threefry_partitionable
# (the default); without it every number changes.
PROBE_NOISE_TAG = 0x7D1A
# Folded into the init key for the probe critic's initial parameters, for the same reason: the
# other networks' keys come from one split that must not change.
PROBE_INIT_TAG = 0x7D1B
PROBE = "probe_critic"  # its name in the train state's params, slow copies and optimiser states


def collection_shape(episode_length: int, transitions: int) -> tuple[int, int]:
    """(envs, steps per env) for about ``transitions`` recorded steps. Each env records at
    least ``episode_length + 1`` steps, the records of one full episode, so that every env ends
    one episode (by its time limit at the latest) and no collection counts nothing."""
    steps = episode_length + 1
    envs = max(1, transitions // steps)
    return envs, max(steps, math.ceil(transitions / envs))


def collect_episodes(agent, env: core.Env, train_state, key, num_steps: int) -> dict:
    """``num_steps`` records of every env of the batched, auto-resetting ``env`` (as
    ``core.wrap_for_training`` makes it), acted on by π⁻ (``policy="target"``), each as replay
    stores a step: π⁻'s action a_t, the reward r_t of arriving at o_t and the flags, plus the
    posteriors s⁻_t ("state") and s⁺_t ("full_state") that acting on o_t left in the carry.
    Every leaf has a leading (num_steps, envs) shape."""
    num_envs = env.batch_shape[0]
    reset_key, key = jax.random.split(key)
    init = (env.reset(reset_key), agent.initial_carry(num_envs), key)

    def step(carry, _):
        env_state, agent_carry, key = carry
        key, act_key = jax.random.split(key)
        agent_carry, action = agent.act(train_state, agent_carry, env_state.obs,
                                        env_state.is_first, act_key, "target")
        record = {"action": action, "reward": env_state.reward, "is_first": env_state.is_first,
                  "is_last": env_state.is_last, "is_terminal": env_state.is_terminal,
                  "state": agent_carry["state"], "full_state": agent_carry["full_state"]}
        return (env.step(env_state, action), agent_carry, key), record

    _, records = jax.lax.scan(step, init, None, length=num_steps)
    return records


def monte_carlo_returns(reward, is_last, discount: float):
    """(G, counted), both shaped like ``reward`` (T, ...): G_t = Σ_k γ^k r_{t+1+k} over the
    rest of step t's episode, and whether step t counts.

    A step counts where its episode ended within the records, by termination or by the time
    limit, and it is not that episode's last step: no action is taken there (the env ignores
    it and resets), training gives imagination from it no weight, and its return is 0 by
    definition. A time-limit end is a truncation, not a termination, and the sum simply ends
    there: G_t is the return π⁻ collected until the episode stopped, not a bootstrapped value,
    so on long episodes cut by the limit both estimates, which look past it, read above G_t."""
    is_last = jnp.asarray(is_last, bool)
    reward = jnp.asarray(reward, f32)
    following = jnp.concatenate([reward[1:], jnp.zeros_like(reward[:1])], 0)  # r_{t+1}

    def step(carry, xs):
        following_return, following_finished = carry
        reward_next, last = xs
        value = jnp.where(last, 0.0, reward_next + discount * following_return)
        finished = last | following_finished
        return (value, finished), (value, finished)

    init = (jnp.zeros_like(reward[0]), jnp.zeros_like(is_last[0]))
    _, (returns, finished) = jax.lax.scan(step, init, (following, is_last), reverse=True)
    return returns, finished & ~is_last


def _lambda_return(agent, traj: dict, rewards, critic: str, train_state):
    """R_0 of each rollout, from the named critic's values of its states."""
    cfg = agent.config
    values = getattr(agent, critic).mean(train_state.params[critic], traj)
    returns = lambda_returns(rewards, values, traj["cont"], cfg.discount, cfg.return_lambda,
                             unroll=rewards.shape[0])
    return returns[0]


def lambda_return_estimates(agent, train_state, episodes: dict, key) -> dict:
    """R⁺_0 ("scaffolded") and R⁻_0 ("target") from every recorded step, shaped like
    ``episodes["reward"]``: each step's posteriors start one rollout of π⁻ of
    ``config.imag_horizon`` steps, as training's starts do."""
    params, cfg = train_state.params, agent.config
    shape, horizon = episodes["reward"].shape, cfg.imag_horizon
    flat = lambda tree: jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), tree)  # noqa: E731
    start, full_start = flat(episodes["state"]), flat(episodes["full_state"])
    terminal = episodes["is_terminal"].reshape(-1)
    starts = terminal.shape[0]
    nested_key, target_key = jax.random.split(key)
    nested_noise = dists.uniform_noise(nested_key, nested_noise_shapes(agent.wm, starts, horizon))
    target_noise = dists.uniform_noise(target_key,
                                       imagine_noise_shapes(agent.wm, starts, horizon))
    traj, _, rewards = imagine_nested(agent.wm, params["wm"], agent.full_wm, params["full_wm"],
                                      agent.actor, params["actor"], start, full_start, terminal,
                                      horizon, nested_noise, cfg.discount)
    scaffolded = _lambda_return(agent, traj, rewards, "critic", train_state)
    traj, _, rewards = imagine(agent.wm, params["wm"], agent.actor, params["actor"], start,
                               terminal, horizon, target_noise, "", cfg.discount)
    target = _lambda_return(agent, traj, rewards, PROBE, train_state)
    return {"scaffolded": scaffolded.reshape(shape), "target": target.reshape(shape)}


def summarize(returns, counted, estimates: dict) -> dict:
    """Means over the counted steps: each estimate's absolute error against G ("mae_<name>"),
    the advantage MAE(target) − MAE(scaffolded), the mean G and the count ("transitions")."""
    weight = counted.astype(f32)
    count = weight.sum()
    mean = lambda x: jnp.sum(x * weight) / jnp.maximum(count, 1.0)  # noqa: E731
    summary = {f"mae_{name}": mean(jnp.abs(estimates[name] - returns)) for name in ESTIMATES}
    summary["advantage"] = summary["mae_target"] - summary["mae_scaffolded"]
    summary["mc_return"] = mean(returns)
    summary["transitions"] = count.astype(jnp.int32)
    return summary


def analyse(agent, env: core.Env, num_steps: int, train_state, key) -> dict:
    """Collect, then estimate: per-step "returns", "counted" and the estimates, and the
    ``summarize`` values under "summary"."""
    collect_key, estimate_key = jax.random.split(key)
    episodes = collect_episodes(agent, env, train_state, collect_key, num_steps)
    returns, counted = monte_carlo_returns(episodes["reward"], episodes["is_last"],
                                           agent.config.discount)
    estimates = lambda_return_estimates(agent, train_state, episodes, estimate_key)
    return {"returns": returns, "counted": counted, **estimates,
            "summary": summarize(returns, counted, estimates)}


def check_agent(agent) -> None:
    """The analysis needs the probe critic and s⁺ while acting (π⁺ exists)."""
    if not isinstance(agent, ProbedAgent):
        raise ValueError("the TD(λ) analysis needs the probe critic: set agent.td_probe=true")
    if not agent.has_explore_policy:
        raise ValueError(f"the TD(λ) analysis starts NLI from the real s⁺, which acting "
                         f"computes only where π⁺ exists; method {agent.method.name!r} has "
                         f"full_policy_rollout_every=0")


def make_analysis(agent, task: core.Env, transitions: int):
    """jit(vmap over seeds) of :func:`analyse` on about ``transitions`` records of π⁻ in the
    unwrapped ``task``: ``analysis(agent_states, keys)`` with a leading seed axis on both."""
    check_agent(agent)
    envs, steps = collection_shape(task.episode_length, transitions)
    env = core.wrap_for_training(task, envs)
    return jax.jit(jax.vmap(functools.partial(analyse, agent, env, steps)))


def analysis_keys(seeds, env_step: int) -> jax.Array:
    """One key per seed from the seed and the env step: the same numbers on a rerun."""
    return jnp.stack([jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(int(seed)),
                                                            ANALYSIS_TAG), env_step)
                      for seed in seeds])


# --------------------------------------------------------------------------------------------
# The probe critic, trained alongside the agent's own critics
# --------------------------------------------------------------------------------------------


class ProbedAgent(Agent):
    """The Agent with a probe critic (``AgentConfig.td_probe``; ``agent.make_agent`` builds it):
    ``probe_critic``, a critic on s⁻ alone trained on π⁻'s rollouts in the target WM with R⁻
    and C⁻, DreamerV3's way, whose λ-return R⁻_0 the analysis compares with NLI's. It has
    params, an optimiser state and a slow copy of its own, its step follows the Agent's critic
    steps (``Agent.extra_trajectories``), and its numbers come from keys of their own
    (``PROBE_INIT_TAG``, ``PROBE_NOISE_TAG``): every other network trains exactly as in the
    Agent, and nothing else reads it."""

    def __init__(self, config, obs_spec, action_spec):
        validate_td_probe(config)
        super().__init__(config, obs_spec, action_spec)
        self.probe_critic = Critic(config.critic, TARGET_STATE, compute_dtype(config.precision))

    @property
    def critics(self) -> dict:
        return {**super().critics, PROBE: self.probe_critic}

    def init(self, key):
        ts = super().init(key)
        probe = self.probe_critic.init(jax.random.fold_in(key, PROBE_INIT_TAG),
                                       input_size(self.config, TARGET_STATE))
        opt = self._optimizer(PROBE).init(ravel_pytree(probe)[0])
        return ts.replace(params={**ts.params, PROBE: probe}, slow={**ts.slow, PROBE: probe},
                          opt={**ts.opt, PROBE: opt})

    def extra_trajectories(self, params, old_params, starts, terminal, key):
        # π⁻ as it generated the other critics' trajectories: before its update.
        traj, metrics = probe_trajectory(self, params, old_params["actor"], starts, terminal, key)
        return {PROBE: traj}, metrics


def probe_trajectory(agent, params, actor_params, starts, terminal, key):
    """The probe critic's training data: π⁻ rolled out in the target WM from the target posteriors, with R⁻,
    C⁻ and the probe critic's own values (DreamerV3's imagination) → ((traj, λ-returns), its
    metrics). Its noise comes from a key of its own (``PROBE_NOISE_TAG``)."""
    cfg, horizon = agent.config, agent.config.imag_horizon
    noise = dists.uniform_noise(jax.random.fold_in(key, PROBE_NOISE_TAG),
                                imagine_noise_shapes(agent.wm, terminal.shape[0], horizon))
    with phase(PROBE), phase("imagine"):
        traj, _, rewards = imagine(agent.wm, params["wm"], agent.actor, actor_params,
                                   starts["post"], terminal, horizon, noise, "",
                                   cfg.discount)
    traj = jax.tree.map(sg, traj)
    values = agent.probe_critic.mean(params[PROBE], traj)
    returns = sg(lambda_returns(sg(rewards), values, traj["cont"], cfg.discount,
                                cfg.return_lambda, unroll=horizon))
    return (traj, returns), {"probe_critic/return_mean": returns.mean()}
