"""The two actors' losses in imagination: π⁺ in the scaffolded world model, π⁻ by Nested Latent
Imagination or in the target world model (docs/algorithm.md §4.3-4.4). ``agent``: the
``Agent`` whose networks and config they read."""

from __future__ import annotations

from scaffolder_jax.dreamer.behavior import (FULL_STATE, TARGET_STATE, actor_loss, bc_loss,
                                             named_state, state_input)
from scaffolder_jax.dreamer.config import SCAFFOLDED
from scaffolder_jax.dreamer.imagine import imagine, imagine_nested
from scaffolder_jax.dreamer.update import phase


def explore_actor_loss(agent, actor_params, params, starts, terminal, retnorm, noise):
    """π⁺: standard imagination in the scaffolded WM with R⁺, C⁺, v⁺
    (docs/algorithm.md §4.3)."""
    cfg = agent.config
    with phase("imagine"):
        traj, dist, rewards = imagine(agent.full_wm, params["full_wm"], agent.full_actor,
                                      actor_params, starts["full_post"], terminal,
                                      cfg.imag_horizon, noise, SCAFFOLDED, cfg.discount)
    with phase("actor_loss"):
        values = agent.full_critic.mean(params["full_critic"], traj)
        loss, (returns, retnorm, mets) = actor_loss(agent.full_actor, cfg, traj, dist,
                                                    rewards, values, retnorm)
    return loss, (traj, returns, retnorm, mets)


def target_actor_loss(agent, actor_params, params, starts, terminal, retnorm, noise):
    """π⁻: NLI (scaffolded dynamics, R⁺, C⁺, v(s⁻, s⁺)) or plain imagination in the target
    WM; plus the BC term for dreamerv3_bc."""
    cfg, method = agent.config, agent.method
    with phase("imagine"):
        if agent.dual and method.train_policy_in_full_wm:
            traj, dist, rewards = imagine_nested(
                agent.wm, params["wm"], agent.full_wm, params["full_wm"], agent.actor,
                actor_params, starts["post"], starts["full_post"], terminal,
                cfg.imag_horizon, noise, cfg.discount)
        else:
            traj, dist, rewards = imagine(agent.wm, params["wm"], agent.actor, actor_params,
                                          starts["post"], terminal, cfg.imag_horizon,
                                          noise, "", cfg.discount)
    with phase("actor_loss"):
        values = agent.critic.mean(params["critic"], traj)
        loss, (returns, retnorm, mets) = actor_loss(agent.actor, cfg, traj, dist, rewards,
                                                    values, retnorm)
    if method.bc_weight:
        teacher_input = state_input(named_state(starts["full_post"], SCAFFOLDED), FULL_STATE)
        teacher = agent.full_actor.mode(agent.full_actor.dist(params["full_actor"],
                                                            teacher_input))
        bc = bc_loss(agent.actor, actor_params,
                     state_input(named_state(starts["post"]), TARGET_STATE), teacher)
        mets["loss/bc"] = bc
        loss = loss + method.bc_weight * bc
    return loss, (traj, returns, retnorm, mets)
