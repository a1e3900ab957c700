"""A sim worker: a shard of environments, the option controller, and the policy that acts.

It steps its environments with the latest policy weights it was given, composes the rewards
(HRL: the bipartite reward of eq. 28-30; sparse: the environment's), talks to the commander
through ``request``/``apply`` (in process: a direct call; as a service: messages), and returns
a compact ``Rollout``. It never touches the optimizer; the learner never touches env internals.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch

from dagcraft.config import TrainConfig
from dagcraft.nets import Actor, sample
from dagcraft.rollout import Rollout
from dagcraft.services.sim.core import N_ACTIONS, CraftSim
from dagcraft.services.sim.options import OptionController, Requests
from dagcraft.services.sim.planner import GoalPlanner
from dagcraft.services.sim.shaping import potential
from dagcraft.world import ENEMY_TARGET, WorldSpec

# answer(requests) -> (env_ids, request_ids, options (k, A)) or None when the answer comes later
Answerer = Callable[[Requests], tuple[np.ndarray, np.ndarray, np.ndarray] | None]


class SimWorker:
    def __init__(self, spec: WorldSpec, cfg: TrainConfig, *, worker: int = 0, num_envs: int | None = None,
                 seed: int | None = None, actor: Actor | None = None):  # fmt: skip
        self.spec, self.cfg, self.worker = spec, cfg, worker
        self.hrl = cfg.mode == "hrl"
        self.mixing = cfg.mode == "mixing"  # Mixing Board: planner goals + PBRS (chapter 5)
        n = num_envs or cfg.num_envs
        seed = cfg.seed + 1000 * worker if seed is None else seed
        obs_mode = "mixing" if self.mixing else "hrl"
        self.sim = CraftSim(spec, n, obs_mode=obs_mode, enemy_mode=cfg.enemy_mode, seed=seed)
        self.sim.reset(seed)
        obs_dim = spec.obs_dim_mixing if self.mixing else spec.obs_dim_hrl
        self.actor = actor or Actor(obs_dim, N_ACTIONS, cfg.ppo.actor_hidden, cfg.ppo.activation)
        self.planner = GoalPlanner(spec) if self.mixing else None
        self.shaping_lambda = cfg.mixing.lambda_init  # lambda_t of eq. 25, set each update
        self.policy_version = 0
        self.gen = torch.Generator().manual_seed(seed)
        h = cfg.hrl
        self.controller = OptionController(
            spec, self.sim.options, stale_steps=h.stale_steps, cooldown=h.cooldown,
            staleness=h.staleness, progress_window=h.progress_window,
        )  # fmt: skip
        if not self.hrl:  # sparse / mixing: no options; every agent's option slot stays IDLE
            self.sim.options[:] = spec.idle_index
            self.sim.build_obs()
        if self.mixing:
            self.set_weights(np.full(len(spec.targets), 1.0))
        self._opt_target = np.array([o.target for o in spec.options], np.intp)
        self._path = spec.path_distances.reshape(-1) if spec.shaping_distance == "path" else None
        self._enemy_target = spec.target_index.get(ENEMY_TARGET, -1)
        self._territory = None
        if self._path is not None and spec.enemy is not None:
            terr = np.zeros(spec.height * spec.width, bool)
            for cx, cy in spec.enemy.territory.cells():
                terr[cy * spec.width + cx] = True
            self._territory = terr
        self._opt_idle = np.array([o.is_idle for o in spec.options], bool)
        self.answer: Answerer | None = None
        # called before every step with "are all envs paused?": a service applies the answers
        # that arrived meanwhile (and blocks briefly when nothing can step)
        self.poll: Callable[[bool], None] | None = None
        self.env_steps = 0

    # ---- policy ------------------------------------------------------------------------------
    def load_policy(self, state_dict: dict, version: int) -> None:
        self.actor.load_state_dict(state_dict)
        self.policy_version = version

    # ---- Mixing Board link -------------------------------------------------------------------
    def set_weights(self, weights: np.ndarray) -> None:
        """New post-EMA weight vector (one per target): the planner's goals follow it."""
        assert self.planner is not None, "set_weights is for mode 'mixing'"
        self.planner.set_weights(weights)
        self.sim.goals[:] = self.planner.goals(self.sim.bits)
        self.sim.build_obs()

    def _goal_potentials(self, goals: np.ndarray) -> np.ndarray:
        return self._target_potentials(goals)

    def _target_potentials(self, targets: np.ndarray) -> np.ndarray:
        """Phi toward each agent's target (N, A): ``d_max`` minus the Euclidean distance to its
        position (eq. 23), or with ``shaping.distance: path`` minus the moves to its zone
        around the river (the enemy, which moves, stays Euclidean)."""
        sim = self.sim
        tx, ty = sim.target_xy(targets)
        phi = potential(sim.x, sim.y, tx, ty, self.spec.d_max)
        if self._path is not None:
            h, w = self.spec.height, self.spec.width
            safe = np.maximum(targets, 0)
            moves = self._path[(safe * h + sim.y) * w + sim.x]
            use = targets != self._enemy_target
            if self._territory is not None:  # outside its territory: the way to the enemy's home
                use |= ~self._territory[sim.y * w + sim.x]
            phi = np.where(use, np.float32(self.spec.d_max) - moves, phi)
        return phi

    # ---- commander link ----------------------------------------------------------------------
    def apply_answer(
        self, env_ids: np.ndarray, request_ids: np.ndarray, options: np.ndarray
    ) -> int:
        n = self.controller.apply(env_ids, request_ids, options)
        self.sim.build_obs()
        return n

    def _potentials(self, options: np.ndarray) -> np.ndarray:
        return self._target_potentials(self._opt_target[options])

    # ---- rollout -----------------------------------------------------------------------------
    def collect(self, num_steps: int | None = None) -> Rollout:
        t_len = num_steps or self.cfg.num_steps
        sim, ctrl, spec = self.sim, self.controller, self.spec
        n, a = sim.num_envs, sim.n_agents
        h, gamma = self.cfg.hrl, self.cfg.ppo.gamma
        state = np.empty((t_len + 1, n, spec.state_dim), np.float32)
        raw0 = sim.raw_state()
        raw = {k: np.empty((t_len + 1, *v.shape), v.dtype) for k, v in raw0.items()}
        options = np.empty((t_len + 1, n, a), np.int8)
        actions = np.empty((t_len, n, a), np.int8)
        logps = np.empty((t_len, n, a), np.float32)
        rewards = np.empty((t_len, n, a), np.float32)
        env_rewards = np.empty((t_len, n), np.float32)
        dones = np.empty((t_len, n), bool)
        masks = np.empty((t_len, n), bool)
        finals: dict[str, list] = {"bits": [], "ret": [], "len": [], "over": [], "env": []}
        obs_t = torch.from_numpy(sim.obs)  # a view: refreshed in place by every sim step
        first_gain = np.full(len(spec.items), -1, np.int32)
        seen = 0  # items gained so far in this rollout
        t0 = time.perf_counter()
        for t in range(t_len):
            if self.poll is not None:
                self.poll(self.hrl and bool(ctrl.pending.all()))
            state[t] = sim.state
            options[t] = sim.goals + 1 if self.mixing else sim.options
            for k in CraftSim.RAW:
                raw[k][t] = getattr(sim, k)
            active = ~ctrl.pending if self.hrl else None
            with torch.inference_mode():
                logp_all = self.actor.act_log_probs(obs_t)
                act = sample(logp_all, self.gen)
                logp = logp_all.gather(-1, act.unsqueeze(-1)).squeeze(-1)
            act_np = act.numpy()
            actions[t] = act_np
            logps[t] = logp.numpy()
            if self.hrl:
                acting = sim.options.copy()
                phi_prev = self._potentials(acting)
            elif self.mixing:
                goals = sim.goals.copy()
                phi_prev = self._goal_potentials(goals)
            sim.step(act_np, active)
            done = sim.terminated | sim.truncated
            env_rewards[t] = sim.rewards
            dones[t] = done
            masks[t] = True if active is None else active
            gained = int(np.bitwise_or.reduce(sim.gained)) & ~seen
            if gained:
                seen |= gained
                first_gain[[i for i in range(len(first_gain)) if gained >> i & 1]] = t
            if len(sim.done_ids):
                finals["bits"].append(sim.final_bits)
                finals["ret"].append(sim.final_return)
                finals["len"].append(sim.final_length)
                finals["over"].append(sim.final_game_over)
                finals["env"].append(sim.done_ids)
            if self.hrl:
                success = ctrl.success(sim.gained, acting)
                phi_next = self._potentials(acting)
                shaped = ~self._opt_idle[acting] & ~done[:, None]
                f = np.where(shaped, gamma * phi_next - phi_prev, 0.0) * h.intrinsic_scale
                intrinsic = np.where(success, h.success_bonus, f)
                rewards[t] = sim.rewards[:, None] + h.alpha_intr * intrinsic
                rewards[t][~active] = 0.0
                # after an auto-reset phi_next is of the new episode: progress restarts there
                requests = ctrl.after_step(active, success, sim.done_ids, sim.bits, phi_next)
                if requests is not None and self.answer is not None:
                    reply = self.answer(requests)
                    if reply is not None:
                        self.apply_answer(*reply)
            elif self.mixing:
                # eq. 24-25: r = r_env + lambda_t * 0.05 * (gamma Phi' - Phi) toward each agent's goal
                phi_next = self._goal_potentials(goals)
                shaped = (goals >= 0) & ~done[:, None]
                f = np.where(shaped, gamma * phi_next - phi_prev, 0.0) * self.cfg.mixing.pbrs_scale
                rewards[t] = sim.rewards[:, None] + self.shaping_lambda * f
                if sim.gained.any() or len(sim.done_ids):  # the inventory moved: new goals
                    if len(sim.done_ids):
                        sim.options[sim.done_ids] = spec.idle_index
                    sim.goals[:] = self.planner.goals(sim.bits)
                    sim.build_obs()
            else:
                rewards[t] = sim.rewards[:, None]
                if len(sim.done_ids):
                    sim.options[sim.done_ids] = spec.idle_index
                    sim.build_obs()
        state[t_len] = sim.state
        options[t_len] = sim.goals + 1 if self.mixing else sim.options
        for k in CraftSim.RAW:
            raw[k][t_len] = getattr(sim, k)
        ro = Rollout(
            state=state, options=options, actions=actions, logp=logps, rewards=rewards,
            env_rewards=env_rewards, dones=dones, masks=masks,
            policy_version=self.policy_version, worker=self.worker, raw=raw,
            episodes={
                "final_bits": _cat(finals["bits"], np.intp),
                "final_return": _cat(finals["ret"], np.float32),
                "final_length": _cat(finals["len"], np.int32),
                "game_over": _cat(finals["over"], bool),
                "env_id": _cat(finals["env"], np.int64),
            },
            first_gain=first_gain, commander_queries=ctrl.counters["queries"],
            staleness_resets=ctrl.counters["stale"], collect_s=time.perf_counter() - t0,
        )  # fmt: skip
        self.env_steps += ro.real_steps()
        return ro

    # ---- checkpointing -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        sim = self.sim
        return {
            "sim": {k: getattr(sim, k).copy() for k in CraftSim._STATE},
            "sim_rng": sim.rng.bit_generator.state,
            "controller": self.controller.state_dict(),
            "gen": self.gen.get_state(),
            "env_steps": self.env_steps,
            "policy_version": self.policy_version,
            "shaping_lambda": self.shaping_lambda,
            "planner_weights": self.planner.weights.copy() if self.planner is not None else None,
        }

    def load_state_dict(self, state: dict) -> None:
        for k, v in state["sim"].items():
            getattr(self.sim, k)[...] = v
        self.sim.rng.bit_generator.state = state["sim_rng"]
        self.controller.load_state_dict(state["controller"])
        self.gen.set_state(state["gen"])
        self.env_steps = state["env_steps"]
        self.policy_version = state["policy_version"]
        self.shaping_lambda = state.get("shaping_lambda", self.shaping_lambda)
        if self.planner is not None and state.get("planner_weights") is not None:
            self.planner.set_weights(state["planner_weights"])  # the goals are in the sim state
        self.sim.build_obs()


def _cat(parts: list, dtype) -> np.ndarray:
    return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(0, dtype)
