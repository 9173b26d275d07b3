"""Config, presets and bad input: no compilation, only construction."""

import dataclasses

import numpy as np
import pytest

from envs_mjx.core import ActionSpec, KeySpec, ObsSpec, image, vector
from scaffolder_jax.dreamer import config as cfg_lib
from scaffolder_jax.dreamer.agent import Agent
from experiments.settings import TASK_SETTINGS, agent_config
from scaffolder_jax.dreamer.config import METHODS, apply_overrides, make_agent_config
from scaffolder_jax.sizes import SIZES

SPEC = ObsSpec.from_keys(obs=vector(3, "target"), flag=vector(2, "privileged"),
                         cam=image(16, 16, "privileged"))
TASK_IDS = ("blind_pick blind_locomotion blind_deaf_piano blind_pen blind_cube noisy_monkey "
            "wrist_pick_place occluded_pick_place visual_pen visual_cube blind_nav bumps_2d "
            "car_flag").split()
SMALL_TASKS = ("blind_nav", "bumps_2d", "car_flag")
PROBE_IDS = ("probe_constant", "probe_sign", "probe_cue", "probe_privileged_cue", "probe_look")


def test_task_settings_cover_every_task_with_the_spec_values():
    assert set(TASK_SETTINGS) == set(TASK_IDS) | set(PROBE_IDS)
    for task in TASK_IDS:
        s = TASK_SETTINGS[task]
        assert (s.batch_size, s.batch_length, s.imag_horizon, s.eval_episodes) == (16, 64, 15, 15)
        assert s.paper_num_envs == (1 if task == "noisy_monkey" else 4)
    # The MJX tasks collect with many envs at the paper's train ratio; the small tasks as in
    # the paper.
    for task in TASK_IDS:
        s = TASK_SETTINGS[task]
        wide = {16: 256, 512: 64}[s.train_ratio] if task not in SMALL_TASKS else s.paper_num_envs
        assert s.num_envs == wide, task
    assert TASK_SETTINGS["blind_deaf_piano"].horizon == 6
    assert TASK_SETTINGS["visual_pen"].expl_until == 500_000
    assert TASK_SETTINGS["visual_cube"].replay_size == 500_000
    assert TASK_SETTINGS["blind_cube"].size == "large" and TASK_SETTINGS["blind_cube"].train_ratio == 16
    assert TASK_SETTINGS["car_flag"].effective_replay_size == 250_000
    assert TASK_SETTINGS["bumps_2d"].eval_every == 10_000


def test_make_agent_config_applies_task_then_size():
    piano = agent_config("scaffolder", task="blind_deaf_piano")
    assert piano.size == "large" and piano.rssm.deter == 2048
    assert piano.discount == pytest.approx(1 - 1 / 6)
    cube = agent_config("scaffolder", task="blind_cube")
    assert cube.discount == pytest.approx(0.996997, abs=1e-6)
    monkey = agent_config("scaffolder", task="noisy_monkey")
    # the size overrides deter, but the task's encoder MLP width 256 survives
    # (docs/algorithm.md §10)
    assert monkey.rssm.deter == 2048 and monkey.encoder.mlp_units == 256
    assert monkey.decoder.mlp_units == 1024 and monkey.encoder.mlp_layers == 5
    small = make_agent_config("dreamerv3", "small")
    assert (small.rssm.deter, small.rssm.units, small.actor.layers, small.actor.units,
            small.encoder.cnn_depth, small.rssm.stoch, small.rssm.classes) == (
                512, 512, 2, 512, 32, 32, 32)
    xl = make_agent_config("scaffolder", "xlarge")
    assert xl.embed_head.layers == 5 and xl.embed_head.units == 1024 and not xl.embed_head.norm
    assert agent_config("scaffolder", "debug", task="car_flag", horizon=10).horizon == 10
    assert set(SIZES) == {"debug", "xsmall", "small", "medium", "large", "xlarge"}


def test_spec_defaults_of_the_config():
    c = make_agent_config("scaffolder", "small")
    assert (c.model_opt.lr, c.model_opt.eps, c.model_opt.clip) == (1e-4, 1e-8, 1000.0)
    assert (c.actor_opt.lr, c.actor_opt.eps, c.actor_opt.clip) == (3e-5, 1e-5, 100.0)
    assert (c.critic_opt.lr, c.critic_opt.eps, c.critic_opt.clip) == (3e-5, 1e-5, 100.0)
    s = c.loss_scales
    assert (s.dyn, s.rep, s.image, s.vector, s.reward, s.cont, s.embed) == (
        0.5, 0.1, 1.0, 1.0, 1.0, 1.0, 1.0)
    assert (c.actor.entropy, c.actor.minstd, c.actor.maxstd, c.actor.unimix) == (
        3e-4, 0.1, 1.0, 0.01)
    assert (c.critic.outscale, c.reward_head.outscale, c.cont_head.outscale) == (0.0, 0.0, 1.0)
    assert (c.critic.slow_fraction, c.critic.slowreg, c.return_lambda) == (0.02, 1.0, 0.95)
    assert (c.retnorm.decay, c.retnorm.max, c.retnorm.perclo, c.retnorm.perchi) == (
        0.99, 1.0, 5.0, 95.0)
    assert (c.dyn_free, c.rep_free, c.precision) == (1.0, 1.0, "bfloat16")


def test_presets_are_data_with_the_spec_switches():
    assert set(METHODS) == {"scaffolder", "dreamerv3", "dreamerv3_privileged",
                            "informed_dreamer", "dreamerv3_bc", "guided_obs", "no_scaff_wm",
                            "no_scaff_critic", "no_scaff_explore", "no_scaff_repr"}
    base = cfg_lib.METHOD_PRESETS["scaffolder"]
    diff = {name: {f.name for f in dataclasses.fields(base)
                   if getattr(m, f.name) != getattr(base, f.name)} - {"name"}
            for name, m in cfg_lib.METHOD_PRESETS.items()}
    assert diff["scaffolder"] == set()
    assert diff["no_scaff_wm"] == {"train_policy_in_full_wm", "critic_inputs"}
    assert diff["no_scaff_critic"] == {"critic_inputs"}
    assert diff["no_scaff_explore"] == {"full_policy_rollout_every"}
    assert diff["no_scaff_repr"] == {"dec_keys"}
    assert diff["dreamerv3_bc"] == {"pred_embed", "train_policy_in_full_wm", "critic_inputs",
                                    "dec_keys", "model_opt_shared", "bc_weight"}
    assert cfg_lib.METHOD_PRESETS["dreamerv3_bc"].bc_weight == 0.01
    assert cfg_lib.METHOD_PRESETS["guided_obs"].guided_keep_until == 0.5
    assert cfg_lib.METHOD_PRESETS["dreamerv3_privileged"].eval_obs == "full"
    for name in ("dreamerv3", "dreamerv3_privileged", "informed_dreamer", "guided_obs"):
        assert cfg_lib.METHOD_PRESETS[name].arch == "single"
    assert apply_overrides(make_agent_config("dreamerv3_bc", "debug"),
                           {"method.bc_weight": 0.1}).method.bc_weight == 0.1


def test_unknown_names_are_clear_errors():
    with pytest.raises(ValueError, match="unknown method 'dreamer'.*scaffolder"):
        make_agent_config("dreamer", "debug")
    with pytest.raises(ValueError, match="unknown model size 'huge'.*xsmall"):
        make_agent_config("scaffolder", "huge")
    with pytest.raises(ValueError, match="unknown task 'pong'.*blind_pick"):
        agent_config("scaffolder", task="pong")
    with pytest.raises(ValueError, match="unknown task setting.*horizn"):
        agent_config("scaffolder", task="car_flag", horizn=3)
    with pytest.raises(ValueError, match="needs a size"):
        make_agent_config("scaffolder")
    with pytest.raises(ValueError, match="unknown field 'detr' in rssm; valid fields: .*deter"):
        apply_overrides(make_agent_config("scaffolder", "debug"), {"rssm.detr": 3})


def test_invalid_switch_combinations_are_rejected():
    debug = make_agent_config("scaffolder", "debug")
    with pytest.raises(ValueError, match="needs the embed head"):
        apply_overrides(debug, {"method.pred_embed": False})
    with pytest.raises(ValueError, match="critic_inputs must be"):
        apply_overrides(debug, {"method.train_policy_in_full_wm": False})
    with pytest.raises(ValueError, match="single-WM"):
        apply_overrides(make_agent_config("dreamerv3", "debug"),
                        {"method.critic_inputs": cfg_lib.STATE_INPUTS})
    with pytest.raises(ValueError, match="critic_inputs"):
        apply_overrides(debug, {"method.critic_inputs": ("deter", "hidden")})
    with pytest.raises(ValueError, match="eval_obs='full' needs"):
        apply_overrides(make_agent_config("dreamerv3", "debug"), {"method.eval_obs": "full"})


def _debug(method, **overrides):
    return apply_overrides(make_agent_config(method, "debug"), overrides)


def test_bad_observation_keys_are_named():
    with pytest.raises(ValueError, match=r"\['lidar'\].*neither stream.*target keys: \['obs'\]"):
        Agent(_debug("scaffolder", **{"method.dec_keys": ("obs", "lidar")}), SPEC, ActionSpec(2))
    # an image key whose shape is not a square power-of-two image
    wide = ObsSpec.from_keys(obs=vector(3, "target"), pano=image(16, 32, "privileged"))
    with pytest.raises(ValueError, match="image key 'pano' has shape \\(16, 32, 3\\)"):
        Agent(_debug("scaffolder"), wide, ActionSpec(2))
    odd = ObsSpec.from_keys(obs=vector(3, "target"), cam=image(12, 12, "target"))
    with pytest.raises(ValueError, match="image key 'cam'.*power of two"):
        Agent(_debug("dreamerv3"), odd, ActionSpec(2))
    # a spec that claims "image" for a rank-2 array (bypassing KeySpec's own check)
    fake = KeySpec((16, 16, 3), np.uint8, "image", "privileged")
    object.__setattr__(fake, "shape", (16, 48))
    broken = ObsSpec(target={"obs": vector(3, "target")}, privileged={"cam": fake})
    with pytest.raises(ValueError, match="image key 'cam' has shape \\(16, 48\\)"):
        Agent(_debug("scaffolder"), broken, ActionSpec(2))
    mixed = ObsSpec.from_keys(obs=vector(3, "target"), a=image(16, 16, "privileged"),
                              b=image(32, 32, "privileged"))
    with pytest.raises(ValueError, match="share one resolution"):
        Agent(_debug("scaffolder"), mixed, ActionSpec(2))
    with pytest.raises(ValueError, match="leaves no observation key"):
        Agent(_debug("dreamerv3"), ObsSpec(target={}, privileged={"flag": vector(2, "privileged")}),
              ActionSpec(2))
    with pytest.raises(ValueError, match="precision must be 'bfloat16' or 'float32'"):
        _debug("dreamerv3", precision="float16")   # the config refuses it on construction


def test_logging_and_sim_state_keys_never_reach_the_networks():
    spec = ObsSpec.from_keys(obs=vector(3, "target"), log_dist=vector(1, "target"),
                             sim_state=vector(5, "privileged"), flag=vector(2, "privileged"))
    agent = Agent(_debug("scaffolder"), spec, ActionSpec(2))
    assert agent.wm.enc_keys.names() == {"obs"}
    assert agent.full_wm.enc_keys.names() == agent.wm.dec_keys.names() == {"obs", "flag"}


def test_key_sets_of_each_preset():
    def agent(method):
        return Agent(_debug(method), SPEC, ActionSpec(2))

    everything, target = {"obs", "flag", "cam"}, {"obs"}
    a = agent("scaffolder")
    assert a.wm.enc_keys.names() == target and a.wm.dec_keys.names() == everything
    assert a.full_wm.enc_keys.names() == a.full_wm.dec_keys.names() == everything
    assert a.full_wm.embed_head is not None and a.has_explore_policy
    assert agent("no_scaff_repr").wm.dec_keys.names() == target
    assert agent("no_scaff_critic").critic.inputs == ("deter", "stoch")
    assert not agent("no_scaff_explore").has_explore_policy
    d = agent("dreamerv3")
    assert d.full_wm is None and not d.has_explore_policy
    assert d.wm.enc_keys.names() == d.wm.dec_keys.names() == target
    p = agent("dreamerv3_privileged")
    assert p.wm.enc_keys.names() == p.wm.dec_keys.names() == everything
    i = agent("informed_dreamer")
    assert i.wm.enc_keys.names() == target and i.wm.dec_keys.names() == everything
    g = agent("guided_obs")
    assert g.guided and g.wm.enc_keys.names() == everything
    bc = agent("dreamerv3_bc")
    assert bc.full_wm.embed_head is None and bc.wm.dec_keys.names() == target
    assert bc.has_explore_policy and bc.critic.inputs == ("deter", "stoch")
