"""K agents (2 to 4) end to end, on the suite's 3- and 4-agent worlds: the PettingZoo env (its
own API test), the observation and critic sizes, a short HRL and Mixing run (oracle, planner,
cooperative subtasks), the commander's prompts and the fine-tuning data, a rendered frame."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from dagcraft.config import TrainConfig
from dagcraft.contracts import Trigger
from dagcraft.render import Renderer
from dagcraft.services.commander import prompts
from dagcraft.services.commander.oracle import oracle_plan
from dagcraft.services.sim.pettingzoo_env import DagcraftParallelEnv
from dagcraft.train import train
from dagcraft.world import load_world, suite_path

WORLDS = {"trio": 3, "gen-k4-d3-t1": 4, "gen-k3-d4-t0": 3}


@pytest.fixture(scope="module", params=sorted(WORLDS))
def world(request):
    return request.param, load_world(suite_path() / f"{request.param}.yaml")


def test_the_pettingzoo_env_has_k_agents(world):
    name, spec = world
    env = DagcraftParallelEnv(spec)
    assert env.possible_agents == [f"agent_{a}" for a in range(WORLDS[name])]
    parallel_api_test(env, num_cycles=30)
    obs, _ = env.reset(seed=0)
    assert all(o.shape == (spec.obs_dim_hrl,) for o in obs.values())


@pytest.mark.parametrize("mode", ["hrl", "mixing"])
def test_a_short_run_trains_with_k_agents(world, mode, tmp_path):
    name, spec = world
    cfg = TrainConfig(name=f"k-{mode}", mode=mode, world=str(suite_path() / f"{name}.yaml"),
                      num_envs=8, num_steps=16, run_dir=str(tmp_path), log_every=1000)  # fmt: skip
    cfg.commander.backend = "oracle" if mode == "hrl" else "scripted"
    cfg.ppo.num_epochs = 1
    tr = train(cfg, progress=False, max_updates=2)
    assert tr.learner.updates == 2
    assert tr.learner.critic.net[0].in_features == spec.state_dim + spec.n_agents * len(
        spec.options
    )
    assert tr.worker.sim.obs.shape == (8, spec.n_agents, spec.obs_dim_hrl if mode == "hrl"
                                       else spec.obs_dim_mixing)  # fmt: skip
    if mode == "mixing":  # every agent gets a goal from the planner (or none: -1)
        goals = tr.worker.planner.table
        assert goals.shape[1] == spec.n_agents and (goals < len(spec.targets)).all()


def test_the_oracle_sends_enough_agents_to_a_cooperative_subtask(world):
    _, spec = world
    for bits in spec.reachable_inventories():
        plan = oracle_plan(spec, bits)
        for sub in spec.available(bits):
            n = sum(spec.options[o].subtask == sub.name for o in plan)
            assert n == 0 or n >= sub.agents_required, (spec.names(bits), sub.name, plan)


def test_prompts_and_a_frame_name_every_agent(world):
    _, spec = world
    state = prompts.PromptState(0, spec.initial_option_indices,
                                (Trigger.SUCCESS,) + (Trigger.NONE,) * (spec.n_agents - 1))  # fmt: skip
    text = "\n".join(
        m["content"] for m in prompts.messages(spec, state, reflection=False, stale_steps=150)
    )
    for a in range(spec.n_agents):
        assert f"agent_{a}_option" in text and f"Agent {a} Status" in text
    from dagcraft.services.sim.core import CraftSim

    sim = CraftSim(spec, 1, obs_mode="hrl", seed=0)
    sim.reset(0)
    image = Renderer(spec, cell=6).draw(sim, 0)
    assert (
        image.ndim == 3
        and image.shape[2] == 3
        and np.unique(image.reshape(-1, 3), axis=0).shape[0] > 10
    )
