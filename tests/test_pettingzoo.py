"""The PettingZoo Parallel wrapper: the official API and seed tests, and its own contract."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from dagcraft.services.sim.core import INTERACT, UP
from dagcraft.services.sim.pettingzoo_env import DagcraftParallelEnv, parallel_env
from dagcraft.world import load_world

SPEC = load_world()
AGENTS = ["agent_0", "agent_1"]
OBS_DIMS = {"hrl": SPEC.obs_dim_hrl, "mixing": SPEC.obs_dim_mixing}


def wait_actions(env: DagcraftParallelEnv) -> dict[str, int]:
    return dict.fromkeys(env.agents, UP)


@pytest.mark.parametrize("obs_mode", ["hrl", "mixing"])
def test_parallel_api(obs_mode):
    env = DagcraftParallelEnv(obs_mode=obs_mode)
    with warnings.catch_warnings():
        # the API test reports missing or extra keys as warnings: make them failures
        warnings.filterwarnings("error", module=r"pettingzoo\.test.*")
        parallel_api_test(env, num_cycles=1000)
    # 1000 cycles outlast the 800-step episode: the test ran into its end
    assert env.agents == [] and bool(env.sim.truncated[0])


def test_parallel_seed():
    parallel_seed_test(lambda: DagcraftParallelEnv(), num_cycles=300)


def test_parallel_env_constructor():
    env = parallel_env(obs_mode="mixing", enemy_mode="static")
    assert isinstance(env, DagcraftParallelEnv)
    assert env.sim.obs_mode == "mixing" and env.sim.enemy_mode == "static"
    with pytest.raises(ValueError, match="render_mode"):
        DagcraftParallelEnv(render_mode="human")


@pytest.mark.parametrize("obs_mode", ["hrl", "mixing"])
def test_observation_spaces_have_the_right_shape_and_contain_the_observations(obs_mode):
    env = DagcraftParallelEnv(obs_mode=obs_mode)
    assert env.possible_agents == AGENTS
    obs, infos = env.reset(seed=3)
    assert set(obs) == set(AGENTS) == set(infos)
    rng = np.random.default_rng(3)
    for step in range(300):
        for a in AGENTS:
            space = env.observation_space(a)
            assert space.shape == (OBS_DIMS[obs_mode],) and space.dtype == np.float32
            assert obs[a].shape == space.shape and obs[a].dtype == np.float32
            assert space.contains(obs[a]), (step, a, obs[a])
            assert env.action_space(a).n == 5
        obs, *_ = env.step({a: int(rng.integers(5)) for a in AGENTS})
    assert env.observation_space("agent_0") is env.observation_space("agent_0")


def test_infos_report_inventory_option_and_hp():
    env = DagcraftParallelEnv()
    _, infos = env.reset(seed=0)
    assert infos["agent_0"]["option"] == "COLLECT_WOOD"
    assert infos["agent_1"]["option"] == "COLLECT_STONE"
    assert infos["agent_0"]["inventory"] == dict.fromkeys(SPEC.items, 0)
    assert infos["agent_1"]["hp"] == float(SPEC.agent_hp)


def test_rewards_are_shared_and_milestones_pay():
    env = DagcraftParallelEnv()
    env.reset(seed=0)
    wood = SPEC.zones[SPEC.target_index["wood"]].rect
    env.sim.x[0, 0], env.sim.y[0, 0] = wood.x + 1, wood.y + 1
    env.sim.x[0, 1], env.sim.y[0, 1] = 0, 0
    _, rewards, _, _, infos = env.step({"agent_0": INTERACT, "agent_1": UP})
    assert rewards == dict.fromkeys(AGENTS, pytest.approx(2.0 + SPEC.step_penalty))
    assert infos["agent_0"]["inventory"]["wood"] == 1
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(200):
        _, rewards, terms, truncs, _ = env.step({a: int(rng.integers(5)) for a in AGENTS})
        assert rewards["agent_0"] == rewards["agent_1"]
        assert terms["agent_0"] == terms["agent_1"] and truncs["agent_0"] == truncs["agent_1"]
        seen.add(rewards["agent_0"])
    assert seen  # the loop ran and compared


def test_stepping_after_the_episode_ends_raises():
    env = DagcraftParallelEnv()
    env.reset(seed=1)
    steps = 0
    truncs = {}
    while env.agents:
        _, _, _, truncs, _ = env.step(wait_actions(env))
        steps += 1
        assert steps <= SPEC.episode_length
    assert steps == SPEC.episode_length and truncs == dict.fromkeys(AGENTS, True)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(dict.fromkeys(AGENTS, UP))
    obs, _ = env.reset(seed=1)  # a reset starts a new episode
    assert env.agents == AGENTS and set(obs) == set(AGENTS)
    env.step(wait_actions(env))


def test_game_over_ends_the_episode_for_both_agents():
    env = DagcraftParallelEnv(enemy_mode="static")
    env.reset(seed=0)
    ex, ey = SPEC.enemy.home
    env.sim.x[0, 0], env.sim.y[0, 0] = ex - 1, ey
    env.sim.hp[0, 0] = SPEC.enemy.attack  # the next hit kills
    _, _, terms, truncs, _ = env.step({"agent_0": INTERACT, "agent_1": UP})
    assert terms == dict.fromkeys(AGENTS, True) and truncs == dict.fromkeys(AGENTS, False)
    assert env.agents == []
    with pytest.raises(RuntimeError):
        env.step(dict.fromkeys(AGENTS, UP))


def test_a_missing_action_raises_key_error():
    env = DagcraftParallelEnv()
    env.reset(seed=0)
    t0 = int(env.sim.t[0])
    with pytest.raises(KeyError, match="agent_1"):
        env.step({"agent_0": UP})
    assert int(env.sim.t[0]) == t0  # nothing was stepped


def test_an_invalid_action_raises_value_error():
    env = DagcraftParallelEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="invalid action"):
        env.step({"agent_0": 5, "agent_1": UP})


def test_set_options_changes_the_one_hot_of_the_next_observation():
    env = DagcraftParallelEnv(obs_mode="hrl")
    obs, _ = env.reset(seed=0)
    base = 5 + SPEC.inventory_slots
    assert obs["agent_0"][base + SPEC.option_index["COLLECT_WOOD"]] == 1
    env.set_options({"agent_0": "MINE_IRON"})
    obs, _, _, _, infos = env.step(wait_actions(env))
    onehot = obs["agent_0"][base:]
    assert onehot.sum() == 1 and onehot[SPEC.option_index["MINE_IRON"]] == 1
    assert obs["agent_1"][base + SPEC.option_index["COLLECT_STONE"]] == 1  # untouched
    assert infos["agent_0"]["option"] == "MINE_IRON"
    env.set_options({"agent_1": "IDLE"})
    obs, *_ = env.step(wait_actions(env))
    assert obs["agent_1"][base + SPEC.idle_index] == 1 and obs["agent_1"][base:].sum() == 1
    obs, _ = env.reset(seed=0)  # a reset restores the initial options
    assert obs["agent_0"][base + SPEC.option_index["COLLECT_WOOD"]] == 1


def test_set_goals_changes_the_goal_code_of_the_next_observation():
    env = DagcraftParallelEnv(obs_mode="mixing")
    obs, _ = env.reset(seed=0)
    assert list(obs["agent_0"][2:5]) == [0, 0, 0]
    env.set_goals({"agent_0": "workbench"})
    obs, *_ = env.step(wait_actions(env))
    code = list(obs["agent_0"][2:5])
    assert code != [0, 0, 0] and list(obs["agent_1"][2:5]) == [0, 0, 0]
    env.set_goals({"agent_0": "gold"})
    obs, *_ = env.step(wait_actions(env))
    assert list(obs["agent_0"][2:5]) != code
    env.set_goals({"agent_0": None})
    obs, *_ = env.step(wait_actions(env))
    assert list(obs["agent_0"][2:5]) == [0, 0, 0]


def test_render_rgb_array():
    pytest.importorskip("dagcraft.services.sim.render")
    env = DagcraftParallelEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[0] > 0 and frame.shape[1] > 0
    assert frame.std() > 0  # something is drawn
    env.step(wait_actions(env))
    assert env.render().shape == frame.shape
    assert DagcraftParallelEnv().render() is None  # no render mode: nothing
    env.close()
