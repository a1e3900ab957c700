"""The pygame renderer (dagcraft.render) and recorded episodes (dagcraft.services.sim.render)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from dagcraft.services.sim.core import DOWN, LEFT, RIGHT, UP, CraftSim
from dagcraft.services.sim.render import Renderer, render_episode, write_gif
from dagcraft.world import WorldSpec, load_world


@pytest.fixture(scope="module")
def spec() -> WorldSpec:
    return load_world()


@pytest.fixture
def sim(spec: WorldSpec) -> CraftSim:
    s = CraftSim(spec, 2, obs_mode="hrl")
    s.reset(0)
    return s


@pytest.fixture(scope="module")
def renderer(spec: WorldSpec) -> Renderer:
    return Renderer(spec, cell=10)


def _cell_pixels(renderer: Renderer, frame: np.ndarray, x: int, y: int) -> np.ndarray:
    c = renderer.cell
    return frame[y * c : (y + 1) * c, x * c : (x + 1) * c]


def test_draw_shape_and_dtype(spec: WorldSpec, sim: CraftSim, renderer: Renderer) -> None:
    frame = renderer.draw(sim, 0)
    assert frame.dtype == np.uint8
    assert frame.shape == renderer.shape
    h, w, ch = frame.shape
    assert ch == 3
    assert w > spec.width * 10  # the grid plus the side panel
    assert h >= spec.height * 10
    assert frame.flags.writeable  # a fresh array, not a view of the surface
    assert renderer.draw(sim, 1).shape == frame.shape
    with pytest.raises(IndexError):
        renderer.draw(sim, 2)


def test_draw_is_deterministic(sim: CraftSim, renderer: Renderer) -> None:
    np.testing.assert_array_equal(renderer.draw(sim, 0), renderer.draw(sim, 0))


def test_frame_changes_after_agents_move(
    spec: WorldSpec, sim: CraftSim, renderer: Renderer
) -> None:
    before = renderer.draw(sim, 0)
    x0, y0 = sim.x[0].copy(), sim.y[0].copy()
    # a move that is always legal: spawns lie on the near side, left of the river
    actions = np.zeros((sim.num_envs, spec.n_agents), np.intp)
    for a in range(spec.n_agents):
        if sim.x[0, a] > 0:
            actions[0, a] = LEFT
        elif sim.x[0, a] < spec.width - 1:
            actions[0, a] = RIGHT
        else:
            actions[0, a] = UP if sim.y[0, a] > 0 else DOWN
    sim.step(actions)
    assert ((sim.x[0] != x0) | (sim.y[0] != y0)).all()
    after = renderer.draw(sim, 0)
    grid = slice(0, renderer.grid_w)
    assert not np.array_equal(before[:, grid], after[:, grid])
    # the cells the agents left and entered both changed
    for a in range(spec.n_agents):
        left = (int(x0[a]), int(y0[a]))
        entered = (int(sim.x[0, a]), int(sim.y[0, a]))
        for cell in (left, entered):
            assert not np.array_equal(
                _cell_pixels(renderer, before, *cell), _cell_pixels(renderer, after, *cell)
            ), (a, cell)


def test_enemy_alive_and_dead_differ(spec: WorldSpec, sim: CraftSim, renderer: Renderer) -> None:
    assert spec.enemy is not None
    ex, ey = int(sim.ex[0]), int(sim.ey[0])
    assert sim.ehp[0] > 0
    alive = _cell_pixels(renderer, renderer.draw(sim, 0), ex, ey)
    sim.ehp[0] = 0
    dead = _cell_pixels(renderer, renderer.draw(sim, 0), ex, ey)
    assert not np.array_equal(alive, dead)

    # the living enemy is mostly red at its cell; the tombstone is not
    def red(p: np.ndarray) -> float:
        p = p.astype(int)
        return float(((p[..., 0] > 150) & (p[..., 1] < 90) & (p[..., 2] < 90)).mean())

    assert red(alive) > 0.3
    assert red(dead) < 0.05


def test_crossing_drawn_once_open(spec: WorldSpec, sim: CraftSim, renderer: Renderer) -> None:
    assert spec.crossing is not None and spec.crossing_item is not None
    sim.bits[0] = 0
    assert not sim.crossing_open()[0]
    closed = renderer.draw(sim, 0)
    sim.bits[0] |= 1 << spec.item_index[spec.crossing_item]
    assert sim.crossing_open()[0]
    opened = renderer.draw(sim, 0)
    for cx, cy in spec.crossing.cells():
        assert not np.array_equal(
            _cell_pixels(renderer, closed, cx, cy), _cell_pixels(renderer, opened, cx, cy)
        ), (cx, cy)
    # closed: water (blue dominates); open: wooden planks (red dominates)
    mid_x = spec.crossing.x + spec.crossing.w // 2
    mid_y = spec.crossing.y + spec.crossing.h // 2
    shut = _cell_pixels(renderer, closed, mid_x, mid_y).reshape(-1, 3).mean(axis=0)
    deck = _cell_pixels(renderer, opened, mid_x, mid_y).reshape(-1, 3).mean(axis=0)
    assert shut[2] > shut[0]
    assert deck[0] > deck[2]
    # the river away from the crossing is unchanged
    river = spec.river
    assert river is not None
    np.testing.assert_array_equal(
        _cell_pixels(renderer, closed, river.x, river.y),
        _cell_pixels(renderer, opened, river.x, river.y),
    )


def test_panel_shows_inventory(spec: WorldSpec, sim: CraftSim, renderer: Renderer) -> None:
    sim.bits[0] = 0
    empty = renderer.draw(sim, 0)
    sim.bits[0] = spec.bits(["wood"])
    wood = renderer.draw(sim, 0)
    panel = slice(renderer.grid_w, renderer.width)
    assert not np.array_equal(empty[:, panel], wood[:, panel])


def test_small_cells_and_other_envs(spec: WorldSpec, sim: CraftSim) -> None:
    small = Renderer(spec, cell=4)
    frame = small.draw(sim, 1)
    assert frame.shape == small.shape
    assert frame.shape[1] == spec.width * 4 + small.panel_w
    with pytest.raises(ValueError, match="cell"):
        Renderer(spec, cell=2)


def test_write_gif_frame_count(tmp_path, sim: CraftSim, renderer: Renderer) -> None:
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(5):
        frames.append(renderer.draw(sim, 0))
        sim.step(rng.integers(0, 5, size=(sim.num_envs, sim.n_agents)))
    path = write_gif(frames, tmp_path / "nested" / "dir" / "clip.gif", fps=10)
    assert path.exists()
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert im.n_frames == len(frames)
        assert im.size == (frames[0].shape[1], frames[0].shape[0])
        assert im.info.get("loop") == 0
        assert im.info.get("duration") == 100
        im.seek(im.n_frames - 1)
        im.convert("RGB").load()
    with pytest.raises(ValueError, match="no frames"):
        write_gif([], tmp_path / "empty.gif")


def test_render_episode_summary(tmp_path, spec: WorldSpec) -> None:
    out = tmp_path / "gifs" / "episode.gif"
    summary = render_episode(spec, out, steps=12, seed=3, every=3, cell=6)
    assert summary["path"] == str(out)
    assert out.exists()
    assert summary["steps"] == 12
    assert summary["frames"] == 1 + 12 // 3
    assert summary["episodes_finished"] == 0
    assert isinstance(summary["items"], list)
    assert set(summary["items"]) <= set(spec.items)
    with Image.open(out) as im:
        assert im.n_frames == summary["frames"]
    # the same seed gives the same recording
    again = render_episode(spec, tmp_path / "again.gif", steps=12, seed=3, every=3, cell=6)
    assert again["frames"] == summary["frames"]
    assert (tmp_path / "again.gif").read_bytes() == out.read_bytes()


def test_render_episode_counts_finished_episodes(tmp_path, spec: WorldSpec) -> None:
    import dataclasses

    short = dataclasses.replace(spec, episode_length=5)
    summary = render_episode(short, tmp_path / "short.gif", steps=11, seed=0, cell=4)
    assert summary["episodes_finished"] == 2
    assert summary["frames"] == 12


def test_render_episode_rejects_unknown_policy(tmp_path, spec: WorldSpec) -> None:
    with pytest.raises(ValueError, match="policy"):
        render_episode(spec, tmp_path / "x.gif", steps=1, policy="greedy")
    assert not (tmp_path / "x.gif").exists()
