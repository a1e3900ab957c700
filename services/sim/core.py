"""The crafting simulator: N environments x A agents, vectorized with NumPy.

Struct-of-arrays state in buffers allocated once (positions, HP, enemy, inventory bit sets,
clocks); ``step`` writes them in place, resets finished environments inside the same call
(auto-reset) and rebuilds the observation buffers. Every random draw comes from the generator
seeded by ``reset(seed)``. The rules are compiled from the world spec into lookup tables
(cell -> zone, cell -> passable, (zone, inventory, agents present) -> subtask), so a step is a
fixed, short sequence of array operations whatever the world.

Rules (thesis chapter 4 and 6.4; choices where the thesis is silent are in docs/decisions.md):
- actions: 0 up, 1 down, 2 left, 3 right, 4 interact. Moves into the grid edge or a blocked
  cell (the river, until the crossing's item is had) leave the agent in place; agents may share
  a cell.
- a subtask that ``consumes`` items removes them from the inventory when it is done (they must
  be made again; each making pays again).
- interact inside a zone makes the first (topological order) subtask of that zone whose
  requirements are had, whose item is not, and whose ``agents_required`` agents stand in the
  zone; agents act in index order within a step, sharing one inventory.
- interact within ``reach`` of the living enemy, with the enemy subtask's requirements had,
  attacks: ``damage_solo`` HP for one attacker, ``damage_both`` when two or more attack in the
  same step. Subtask interactions are resolved before attacks, so an agent camping on the gold
  tile takes the gold on the step after the enemy falls.
- the dynamic enemy moves one cell every ``move_every`` steps toward the nearest agent inside
  its territory (home when none), and hits every agent within ``reach`` for ``attack`` HP
  (scaled by ``armor_factor`` once the armor item is had). An agent at 0 HP ends the episode.
- reward (shared): ``step_penalty`` every step plus each subtask's reward when its item is
  gained (once per episode, since items are 0/1). Terminated on a terminal subtask (gold) or
  game over; truncated at ``episode_length`` steps.
"""

from __future__ import annotations

import numpy as np

from dagcraft.layout import (  # noqa: F401  (action ids are part of the sim's API)
    DOWN,
    INTERACT,
    LEFT,
    N_ACTIONS,
    OBS_MODES,
    RIGHT,
    UP,
    write_obs,
    write_state,
)
from dagcraft.world import ENEMY_TARGET, WorldSpec

_DX = np.array([0, 0, -1, 1, 0], dtype=np.intp)
_DY = np.array([-1, 1, 0, 0, 0], dtype=np.intp)


class CraftSim:
    """Vectorized crafting world. Read state from the public arrays; write only ``options``
    (Meta-Controller) or ``goals`` (Mixing Board planner) and call ``step``.

    With ``auto_reset=False`` (the PettingZoo wrapper) finished environments keep their final
    state until ``reset``; stepping them again is the caller's error.

    After each ``step`` (and ``reset``):
    - ``obs``: (N, A, obs_dim) float32 local observations of the mode chosen at construction;
    - ``state``: (N, state_dim) float32 global state for the centralized critic;
    - ``rewards`` (N,), ``terminated`` (N,), ``truncated`` (N,);
    - ``gained``: (N,) inventory bits gained during the step (before any auto-reset);
    - ``done_ids``/``final_bits``/``final_return``/``final_length``/``final_game_over``: the
      episodes that ended during the step (empty arrays when none did).
    """

    def __init__(
        self,
        spec: WorldSpec,
        num_envs: int,
        *,
        obs_mode: str = "hrl",
        enemy_mode: str | None = None,
        seed: int | None = None,
        auto_reset: bool = True,
    ):
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.spec = spec
        self.num_envs = n = num_envs
        self.n_agents = a = spec.n_agents
        self.obs_mode = obs_mode
        self.auto_reset = auto_reset
        self.enemy_mode = enemy_mode or (spec.enemy.mode if spec.enemy else "static")
        if self.enemy_mode not in ("dynamic", "static"):
            raise ValueError(f"enemy_mode must be 'dynamic' or 'static', got {self.enemy_mode!r}")
        self._compile_tables()

        # ---- state (struct of arrays) ----
        self.x = np.zeros((n, a), np.intp)
        self.y = np.zeros((n, a), np.intp)
        self.hp = np.zeros((n, a), np.float32)
        self.ex = np.zeros(n, np.intp)
        self.ey = np.zeros(n, np.intp)
        self.ehp = np.zeros(n, np.int32)
        self.bits = np.zeros(n, np.intp)  # shared inventory, bit i = item i
        self.t = np.zeros(n, np.int32)  # steps taken in the current episode
        self.options = np.zeros((n, a), np.intp)  # written by the option controller
        self.goals = np.full((n, a), -1, np.intp)  # written by the Mixing Board planner
        self.ep_return = np.zeros(n, np.float32)
        # ---- step outputs ----
        self.rewards = np.zeros(n, np.float32)
        self.terminated = np.zeros(n, bool)
        self.truncated = np.zeros(n, bool)
        self.game_over = np.zeros(n, bool)
        self.gained = np.zeros(n, np.intp)
        obs_dim = spec.obs_dim_hrl if obs_mode == "hrl" else spec.obs_dim_mixing
        self.obs = np.zeros((n, a, obs_dim), np.float32)
        self.state = np.zeros((n, spec.state_dim), np.float32)
        empty = np.zeros(0, np.intp)
        self.done_ids = empty
        self.final_bits = empty
        self.final_return = np.zeros(0, np.float32)
        self.final_length = np.zeros(0, np.int32)
        self.final_game_over = np.zeros(0, bool)
        self.rng = np.random.default_rng(seed)
        self._all = np.arange(n)

    # ------------------------------------------------------------------------------------------
    # Compilation of the world spec into lookup tables
    # ------------------------------------------------------------------------------------------
    def _compile_tables(self) -> None:
        spec = self.spec
        w, h, a = spec.width, spec.height, spec.n_agents
        self._w, self._h = w, h
        hw = w * h
        zone_of = np.zeros(hw, np.intp)  # zone index + 1, 0 = no zone
        for z in spec.zones:
            for cx, cy in z.rect.cells():
                zone_of[cy * w + cx] = z.index + 1
        self._zone1 = zone_of

        passable = np.ones((2, hw), bool)  # [crossing open?, cell]
        if spec.river is not None:
            for cx, cy in spec.river.cells():
                passable[:, cy * w + cx] = False
            if spec.crossing is not None:
                for cx, cy in spec.crossing.cells():
                    passable[1, cy * w + cx] = True
        self._passable = passable.reshape(-1)
        self._crossing_shift = spec.item_index[spec.crossing_item] if spec.crossing_item else -1

        n_items = len(spec.items)
        n_inv = 1 << n_items
        self._n_inv = n_inv
        subs = spec.subtasks
        self._sub_bit = np.array([0] + [1 << spec.item_index[s.produces] for s in subs], np.intp)
        self._sub_clear = np.array([~0] + [~spec.bits(s.consumes) for s in subs], np.intp)
        self._consumes = any(s.consumes for s in subs)
        self._sub_reward = np.array([0.0] + [s.reward for s in subs], np.float32)
        self._sub_terminal = np.array([False] + [s.terminal for s in subs], bool)
        # craft[zone1, inventory, agents in zone] -> subtask index + 1 (0: nothing happens)
        zone_index = {z.name: z.index for z in spec.zones}
        craft = np.zeros((len(spec.zones) + 1, n_inv, a + 1), np.intp)
        inv = np.arange(n_inv)
        for name in reversed(spec.topo_order):  # earlier subtasks overwrite later ones
            s = spec.subtask_by_name[name]
            if s.target == ENEMY_TARGET:
                continue
            req = spec.bits(s.requires)
            ok = ((inv & req) == req) & ((inv >> spec.item_index[s.produces]) & 1 == 0)
            for present in range(s.agents_required, a + 1):
                craft[zone_index[s.target] + 1, ok, present] = s.index + 1
        self._craft = craft.reshape(-1)
        self._craft_stride = (n_inv * (a + 1), a + 1)

        cells = [(cx, cy) for cx, cy in spec.spawn.cells() if passable[0, cy * w + cx]]
        self._spawn_x = np.array([c[0] for c in cells], np.intp)
        self._spawn_y = np.array([c[1] for c in cells], np.intp)

        e = spec.enemy
        self._has_enemy = e is not None
        if e is not None:
            terr = np.zeros(hw, bool)
            for cx, cy in e.territory.cells():
                terr[cy * w + cx] = True
            self._territory = terr
            enemy_sub = next((s for s in subs if s.target == ENEMY_TARGET), None)
            if enemy_sub is None:  # an enemy no subtask fights: it only hurts
                self._enemy_req, self._enemy_bit = -1, 0
                self._enemy_reward, self._enemy_terminal = np.float32(0.0), False
            else:
                self._enemy_req = spec.bits(enemy_sub.requires)
                self._enemy_bit = 1 << spec.item_index[enemy_sub.produces]
                self._enemy_reward = np.float32(enemy_sub.reward)
                self._enemy_terminal = enemy_sub.terminal
            self._armor_bit = 1 << spec.item_index[e.armor_item] if e.armor_item else 0
            self._terr_box = (
                e.territory.x,
                e.territory.x + e.territory.w - 1,
                e.territory.y,
                e.territory.y + e.territory.h - 1,
            )
        # Static target positions (zone centres; the enemy's entry is replaced by its position).
        self._target_xy = np.array(spec.target_positions, np.float32).reshape(-1, 2)
        self._enemy_target = spec.target_index.get(ENEMY_TARGET, -1)

    # ------------------------------------------------------------------------------------------
    # Reset and step
    # ------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset every environment; a seed makes every later draw reproducible."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._reset_envs(self._all)
        self.rewards[:] = 0.0
        self.terminated[:] = False
        self.truncated[:] = False
        self.game_over[:] = False
        self.gained[:] = 0
        self._clear_finals()
        self.build_obs()
        return self.obs

    def _reset_envs(self, ids: np.ndarray) -> None:
        k = len(ids)
        pick = self.rng.integers(0, len(self._spawn_x), size=(k, self.n_agents))
        self.x[ids] = self._spawn_x[pick]
        self.y[ids] = self._spawn_y[pick]
        self.hp[ids] = self.spec.agent_hp
        self.bits[ids] = 0
        self.t[ids] = 0
        self.ep_return[ids] = 0.0
        self.options[ids] = self.spec.initial_option_indices
        self.goals[ids] = -1
        if self._has_enemy:
            e = self.spec.enemy
            self.ex[ids], self.ey[ids] = e.home
            self.ehp[ids] = e.hp

    def _clear_finals(self) -> None:
        self.done_ids = self.done_ids[:0]
        self.final_bits = self.final_bits[:0]
        self.final_return = self.final_return[:0]
        self.final_length = self.final_length[:0]
        self.final_game_over = self.final_game_over[:0]

    _STATE = ("x", "y", "hp", "ex", "ey", "ehp", "bits", "t", "ep_return", "options", "goals")

    def step(self, actions: np.ndarray, active: np.ndarray | None = None) -> None:
        """Advance every environment one step with ``actions`` of shape (N, A), ints in [0, 5).

        ``active`` (N,) bool pauses the envs where it is False: their state is left exactly as
        it was, their reward is 0 and they neither end nor reset (the Meta-Controller pauses
        envs that await the commander)."""
        if active is not None and not active.all():
            paused = np.flatnonzero(~active)
            saved = [getattr(self, k)[paused].copy() for k in self._STATE]
            self._step(actions)
            for k, v in zip(self._STATE, saved, strict=True):
                getattr(self, k)[paused] = v
            self.rewards[paused] = 0.0
            self.terminated[paused] = False
            self.truncated[paused] = False
            self.game_over[paused] = False
            self.gained[paused] = 0
            if len(self.done_ids):
                keep = active[self.done_ids]
                for k in (
                    "done_ids",
                    "final_bits",
                    "final_return",
                    "final_length",
                    "final_game_over",
                ):
                    setattr(self, k, getattr(self, k)[keep])
            self.build_obs()
            return
        self._step(actions)

    def _step(self, actions: np.ndarray) -> None:
        spec = self.spec
        w = self._w
        x, y, bits = self.x, self.y, self.bits
        rewards = self.rewards
        rewards.fill(spec.step_penalty)
        before = bits.copy()

        # Lookups use ndarray.take, not fancy indexing: ~2x faster at these sizes.
        # 1. movement (interact has dx = dy = 0)
        nx = x + _DX.take(actions)
        ny = y + _DY.take(actions)
        np.clip(nx, 0, w - 1, out=nx)
        np.clip(ny, 0, self._h - 1, out=ny)
        cell = ny * w + nx
        if self._crossing_shift >= 0:
            offset = ((bits >> self._crossing_shift) & 1) * (w * self._h)
            ok = self._passable.take(cell + offset[:, None])
        else:
            ok = self._passable.take(cell)
        np.copyto(x, nx, where=ok)
        np.copyto(y, ny, where=ok)
        np.copyto(cell, y * w + x, where=~ok)

        # 2. subtask interactions through the compiled table, agent by agent
        interact = actions == INTERACT
        z = self._zone1.take(cell)
        zone1 = z * interact
        if self.n_agents == 2:  # the agents in each agent's zone, the same for both
            both = 1 + (z[:, 0] == z[:, 1])
            present = (both, both)
        else:
            counts = (z[:, :, None] == z[:, None, :]).sum(axis=2)
            present = tuple(counts[:, k] for k in range(self.n_agents))
        zs, is_ = self._craft_stride
        terminal = np.zeros(self.num_envs, bool)
        for k in range(self.n_agents):
            code = self._craft.take(zone1[:, k] * zs + bits * is_ + present[k])
            if not code.any():  # nobody made anything: every lookup below would be a no-op
                continue
            bits |= self._sub_bit.take(code)
            if self._consumes:  # a subtask that uses up what it required
                bits &= self._sub_clear.take(code)
            rewards += self._sub_reward.take(code)
            terminal |= self._sub_terminal.take(code)

        # 3. the enemy: attacks by agents, then its move and its attack
        game_over = self.game_over
        game_over.fill(False)
        if self._has_enemy:
            terminal |= self._enemy_phase(interact, cell)
            game_over |= (self.hp <= 0).any(axis=1)
            terminal |= game_over

        # 4. clocks, episode bookkeeping, auto-reset
        np.bitwise_and(bits, ~before, out=self.gained)
        self.t += 1
        self.ep_return += rewards
        np.copyto(self.terminated, terminal)
        np.greater_equal(self.t, spec.episode_length, out=self.truncated)
        self.truncated &= ~terminal
        done = terminal | self.truncated
        if done.any():
            ids = np.flatnonzero(done)
            self.done_ids = ids
            self.final_bits = bits[ids]
            self.final_return = self.ep_return[ids]
            self.final_length = self.t[ids]
            self.final_game_over = game_over[ids]
            if self.auto_reset:
                self._reset_envs(ids)
        else:
            self._clear_finals()
        self.build_obs()

    def _enemy_phase(self, interact: np.ndarray, cell: np.ndarray) -> np.ndarray:
        # Few, whole-array NumPy calls: at 1,024 envs each call costs ~1-3 us whatever it does,
        # so the distances are computed once per enemy position and reused.
        e = self.spec.enemy
        x, y, ex, ey, bits = self.x, self.y, self.ex, self.ey, self.bits
        alive = self.ehp > 0
        adx = np.abs(x - ex[:, None])
        ady = np.abs(y - ey[:, None])
        near = np.maximum(adx, ady) <= e.reach
        striking = interact & near
        killed = np.zeros(self.num_envs, bool)
        if striking.any():  # else no damage: the enemy's HP and everything below stay
            armed = (bits & self._enemy_req) == self._enemy_req
            attackers = np.count_nonzero(striking, axis=1) * (alive & armed)
            damage = np.where(attackers >= 2, e.damage_both, attackers * e.damage_solo)
            ehp = self.ehp
            ehp -= damage.astype(np.int32)
            np.maximum(ehp, 0, out=ehp)
            killed = alive & (ehp <= 0)
            if killed.any():
                bits |= killed * self._enemy_bit
                self.rewards += killed * self._enemy_reward
                alive &= ~killed

        if self.enemy_mode == "dynamic":
            # chase the nearest agent inside the territory (the first of equals); go home when
            # there is none
            inside = self._territory[cell]
            dist = np.where(inside, adx + ady, 1 << 30)
            chase = inside.any(axis=1)  # argmin then picks an agent inside
            if self.n_agents == 2:
                second = dist[:, 1] < dist[:, 0]
                kx, ky = np.where(second, x[:, 1], x[:, 0]), np.where(second, y[:, 1], y[:, 0])
            else:
                k = dist.argmin(axis=1)
                kx, ky = x[self._all, k], y[self._all, k]
            tx = np.where(chase, kx, e.home[0])
            ty = np.where(chase, ky, e.home[1])
            ddx, ddy = tx - ex, ty - ey
            adx_t, ady_t = np.abs(ddx), np.abs(ddy)
            reached = np.where(chase, np.maximum(adx_t, ady_t) <= e.reach, (ddx == 0) & (ddy == 0))
            move = alive & ~reached
            if e.move_every > 1:
                move &= self.t % e.move_every == 0
            if move.any():
                along_x = adx_t >= ady_t
                ex += (move & along_x) * np.sign(ddx)
                ey += (move & ~along_x) * np.sign(ddy)
                x0, x1, y0, y1 = self._terr_box
                np.clip(ex, x0, x1, out=ex)
                np.clip(ey, y0, y1, out=ey)
                near = np.maximum(np.abs(x - ex[:, None]), np.abs(y - ey[:, None])) <= e.reach

        if e.attack > 0:
            hit = near & alive[:, None]
            if hit.any():
                scale = np.where(bits & self._armor_bit, np.float32(e.armor_factor),
                                 np.float32(1.0))  # fmt: skip
                self.hp -= hit * (np.float32(e.attack) * scale)[:, None]
        return killed if self._enemy_terminal else np.zeros(self.num_envs, bool)

    # ------------------------------------------------------------------------------------------
    # Observations
    # ------------------------------------------------------------------------------------------
    def build_obs(self) -> None:
        """Rebuild ``state`` and ``obs`` from the state arrays (``step`` and ``reset`` do this;
        call it after writing ``options`` or ``goals`` outside a step)."""
        write_state(
            self.spec,
            self.state,
            self.x,
            self.y,
            self.hp,
            self.ex,
            self.ey,
            self.ehp,
            self.bits,
            self.t,
        )
        per_agent = self.options if self.obs_mode == "hrl" else self.goals + 1
        write_obs(self.spec, self.obs, self.state, per_agent, self.obs_mode)

    # Raw state: the integer arrays the global state is computed from, in compact dtypes (what a
    # rollout ships over the bus; ``write_state`` turns them back into the float state).
    RAW = ("x", "y", "hp", "ex", "ey", "ehp", "bits", "t")

    def raw_state(self) -> dict[str, np.ndarray]:
        small = max(self.spec.width, self.spec.height) <= 256
        pos = np.uint8 if small else np.uint16
        return {
            "x": self.x.astype(pos), "y": self.y.astype(pos), "hp": self.hp.astype(np.float16),
            "ex": self.ex.astype(pos), "ey": self.ey.astype(pos), "ehp": self.ehp.astype(np.int16),
            "bits": self.bits.astype(np.uint16), "t": self.t.astype(np.uint16),
        }  # fmt: skip

    # ------------------------------------------------------------------------------------------
    # Helpers for shaping and inspection
    # ------------------------------------------------------------------------------------------
    def target_xy(self, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (cells, float32) of target indices (N, A); the enemy target follows the
        enemy. Entries < 0 (no target) give position 0 and must be masked by the caller."""
        safe = np.maximum(targets, 0)
        tx = self._target_xy[safe, 0]
        ty = self._target_xy[safe, 1]
        if self._enemy_target >= 0:
            is_enemy = targets == self._enemy_target
            tx = np.where(is_enemy, self.ex[:, None].astype(np.float32), tx)
            ty = np.where(is_enemy, self.ey[:, None].astype(np.float32), ty)
        return tx, ty

    def zone_of(self, env: int, agent: int) -> str | None:
        z = int(self._zone1[self.y[env, agent] * self._w + self.x[env, agent]])
        return self.spec.zones[z - 1].name if z else None

    def crossing_open(self) -> np.ndarray:
        if self._crossing_shift < 0:
            return np.ones(self.num_envs, bool)
        return ((self.bits >> self._crossing_shift) & 1).astype(bool)
