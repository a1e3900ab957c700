"""Off-screen rendering of one environment's state, drawn in code with pygame.

Everything is drawn with ``pygame.draw`` primitives and pygame's built-in default font — no
image assets are loaded. Nothing opens a window: the SDL video driver defaults to ``dummy``
and frames are drawn onto a plain ``pygame.Surface``, then returned as RGB ``uint8`` arrays of
shape ``(H_px, W_px, 3)``. pygame is imported lazily (by the first :class:`Renderer`), so
importing this module stays cheap.

Layout: the grid on the left (``cell`` pixels per cell: grass, the river with its crossing —
wooden planks once the crossing's item is had —, each zone as a coloured block with a glyph and
its display name, the enemy and the agents with HP bars), and a panel on the right (step, the
shared inventory, each agent's current option and HP, the enemy's HP).

- :class:`Renderer` draws frames of any :class:`EnvState` (the simulator itself, or a
  :class:`FrameState` rebuilt from a recorded ``Frame`` by the monitor); :func:`write_gif`
  writes frames as an animated GIF (Pillow). ``services/sim/render.py`` records an episode of
  the simulator; the monitor's dashboard and replay draw recorded frames: both use this one
  renderer, which knows the world spec and nothing of either role.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from dagcraft.world import WorldSpec

__all__ = ["EnvState", "FrameState", "Renderer", "write_gif"]


class EnvState(Protocol):
    """What the renderer reads of an env batch: per env (N, ...) arrays of the state."""

    num_envs: int
    x: np.ndarray  # (N, A)
    y: np.ndarray  # (N, A)
    hp: np.ndarray  # (N, A)
    ex: np.ndarray  # (N,)
    ey: np.ndarray  # (N,)
    ehp: np.ndarray  # (N,)
    bits: np.ndarray  # (N,) inventory bit sets
    t: np.ndarray  # (N,) step of the episode
    options: np.ndarray  # (N, A) option indices
    goals: np.ndarray  # (N, A) Mixing Board goal (target index, -1: none)


@dataclass
class FrameState:
    """One env's state as plain arrays (``num_envs`` 1), e.g. rebuilt from a recorded Frame."""

    spec: WorldSpec
    num_envs: int = 1
    x: np.ndarray = field(init=False)
    y: np.ndarray = field(init=False)
    hp: np.ndarray = field(init=False)
    ex: np.ndarray = field(init=False)
    ey: np.ndarray = field(init=False)
    ehp: np.ndarray = field(init=False)
    bits: np.ndarray = field(init=False)
    t: np.ndarray = field(init=False)
    options: np.ndarray = field(init=False)
    goals: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        a = self.spec.n_agents
        self.x, self.y = np.zeros((1, a), np.intp), np.zeros((1, a), np.intp)
        self.hp = np.full((1, a), float(self.spec.agent_hp), np.float32)
        self.ex, self.ey, self.ehp = (
            np.zeros(1, np.intp),
            np.zeros(1, np.intp),
            np.zeros(1, np.intp),
        )
        self.bits, self.t = np.zeros(1, np.int64), np.zeros(1, np.int64)
        self.options = np.array([self.spec.initial_option_indices], np.intp)
        self.goals = np.full((1, a), -1, np.intp)


Color = tuple[int, int, int]

# ---- palette ---------------------------------------------------------------------------------
GRASS_A: Color = (104, 170, 76)
GRASS_B: Color = (98, 162, 71)
GRASS_TUFT: Color = (76, 134, 56)
WATER: Color = (52, 116, 196)
WATER_DARK: Color = (40, 94, 168)
WATER_WAVE: Color = (128, 182, 236)
PLANK: Color = (168, 118, 66)
PLANK_DARK: Color = (108, 70, 36)
PLANK_LIGHT: Color = (196, 148, 92)
PANEL_BG: Color = (30, 32, 42)
PANEL_LINE: Color = (70, 74, 92)
TEXT: Color = (236, 238, 244)
TEXT_DIM: Color = (128, 132, 148)
TICK_BG: Color = (64, 178, 96)
BAR_BG: Color = (50, 20, 20)
OUTLINE: Color = (20, 20, 26)
WHITE: Color = (255, 255, 255)

AGENT_COLORS: tuple[Color, ...] = (
    (40, 110, 240),  # blue
    (250, 140, 20),  # orange
    (190, 60, 210),  # purple
    (20, 200, 200),  # cyan
    (240, 230, 60),  # yellow
    (240, 90, 150),  # pink
    (140, 230, 60),  # lime
    (245, 245, 245),  # white
)

# zone glyph -> (fill, border)
ZONE_COLORS: dict[str, tuple[Color, Color]] = {
    "wood": ((58, 120, 52), (30, 72, 28)),
    "stone": ((150, 150, 146), (92, 92, 90)),
    "workbench": ((196, 160, 112), (120, 88, 52)),
    "iron": ((84, 88, 100), (46, 48, 58)),
    "bridge": ((214, 190, 138), (140, 110, 64)),
    "gold": ((120, 92, 30), (70, 52, 12)),
    "other": ((180, 140, 200), (100, 70, 120)),
}


def _pygame() -> Any:
    """Import pygame headless (dummy video driver, no greeting) on first use."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import pygame

    if not pygame.font.get_init():
        pygame.font.init()
    return pygame


def _glyph_kind(name: str, display: str) -> str:
    """Which glyph a zone gets: by zone name, else by a keyword of its name or display."""
    if name in ZONE_COLORS:
        return name
    words = f"{name} {display}".lower()
    keys = {
        "wood": ("wood", "forest", "tree"),
        "stone": ("stone", "rock", "quarry"),
        "workbench": ("bench", "table", "craft", "anvil"),
        "iron": ("iron", "ore", "mine"),
        "bridge": ("bridge", "plank"),
        "gold": ("gold", "coin", "treasure"),
    }
    for kind, words_of in keys.items():
        if any(w in words for w in words_of):
            return kind
    return "other"


def _mix(a: Color, b: Color, t: float) -> Color:
    return (
        round(a[0] + (b[0] - a[0]) * t),
        round(a[1] + (b[1] - a[1]) * t),
        round(a[2] + (b[2] - a[2]) * t),
    )


def _hp_color(frac: float) -> Color:
    """Green at full HP, yellow at half, red near zero."""
    frac = min(max(frac, 0.0), 1.0)
    if frac >= 0.5:
        return _mix((230, 200, 40), (60, 200, 70), (frac - 0.5) * 2)
    return _mix((220, 50, 40), (230, 200, 40), frac * 2)


class Renderer:
    """Draws the current state of one environment of a :class:`CraftSim` as an RGB array.

    The static layers (grass, river, zones and their labels) are drawn once per crossing state
    and cached; each :meth:`draw` blits the cached layer, then the crossing, enemy, agents and
    the side panel. ``cell`` is the side of a grid cell in pixels (10 gives a 600x600 grid for
    the thesis world, plus the panel).
    """

    def __init__(self, spec: WorldSpec, cell: int = 10):
        if cell < 4:
            raise ValueError(f"cell must be >= 4 pixels, got {cell}")
        self.spec = spec
        self.cell = cell
        self._zone_at = {cell_xy: z for z in spec.zones for cell_xy in z.rect.cells()}
        pg = self._pg = _pygame()
        self.grid_w = spec.width * cell
        self.grid_h = spec.height * cell
        self.panel_w = max(210, 22 * cell)
        self.pad = 10
        self.font = pg.font.Font(None, 20)
        self.font_title = pg.font.Font(None, 24)
        self.font_small = pg.font.Font(None, 17)
        self.font_label = pg.font.Font(None, max(14, round(cell * 1.6)))
        self.font_agent = pg.font.Font(None, max(12, round(cell * 1.7)))
        self.line = self.font.get_linesize() + 4
        self.width = self.grid_w + self.panel_w
        self.height = max(self.grid_h, self._panel_height())
        self._surface = pg.Surface((self.width, self.height))
        self._static: dict[bool, Any] = {}

    # ---- geometry ------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        """The shape of every frame: (height, width, 3)."""
        return (self.height, self.width, 3)

    def cell_center(self, x: int, y: int) -> tuple[int, int]:
        """Pixel (column, row) of the centre of grid cell (x, y)."""
        c = self.cell
        return (x * c + c // 2, y * c + c // 2)

    def _cell_rect(self, x: int, y: int, w: int = 1, h: int = 1) -> Any:
        c = self.cell
        return self._pg.Rect(x * c, y * c, w * c, h * c)

    def _panel_height(self) -> int:
        spec = self.spec
        rows = 2 + 1 + len(spec.items) + 1 + 3 * spec.n_agents + (2 if spec.enemy else 0)
        return self.pad * 2 + rows * self.line + 5 * 12

    def _crossing_open(self, bits: int) -> bool:
        item = self.spec.crossing_item
        return item is None or bool(bits & self.spec.bits([item]))

    # ---- drawing -------------------------------------------------------------------------------
    def draw(self, sim: EnvState, env: int = 0) -> np.ndarray:
        """Draw environment ``env`` of ``sim``; returns a fresh (H, W, 3) uint8 RGB array."""
        pg = self._pg
        if not 0 <= env < sim.num_envs:
            raise IndexError(f"env {env} out of range [0, {sim.num_envs})")
        surf = self._surface
        surf.fill(PANEL_BG)
        is_open = self._crossing_open(int(sim.bits[env]))
        surf.blit(self._static_layer(is_open), (0, 0))
        if self.spec.enemy is not None:
            self._draw_enemy(surf, int(sim.ex[env]), int(sim.ey[env]), int(sim.ehp[env]))
        self._draw_agents(surf, sim, env)
        self._draw_panel(surf, sim, env)
        raw = pg.image.tobytes(surf, "RGB")
        return np.frombuffer(raw, np.uint8).reshape(self.height, self.width, 3).copy()

    def _static_layer(self, crossing_open: bool) -> Any:
        if crossing_open not in self._static:
            pg = self._pg
            layer = pg.Surface((self.grid_w, self.grid_h))
            self._draw_grass(layer)
            self._draw_river(layer, crossing_open)
            for zone in self.spec.zones:
                self._draw_zone(layer, zone.name, zone.display, zone.rect)
            for zone in self.spec.zones:  # labels last: never covered by a neighbour's glyph
                self._draw_label(layer, zone.display, zone.rect)
            self._static[crossing_open] = layer
        return self._static[crossing_open]

    def _draw_grass(self, surf: Any) -> None:
        pg, c = self._pg, self.cell
        surf.fill(GRASS_A)
        for y in range(self.spec.height):
            for x in range(self.spec.width):
                if (x + y) % 2:
                    surf.fill(GRASS_B, self._cell_rect(x, y))
        rng = np.random.default_rng(12345)  # fixed: the same tufts on every frame
        n = self.spec.width * self.spec.height // 6
        xs = rng.integers(0, self.grid_w, n)
        ys = rng.integers(0, self.grid_h, n)
        h = max(2, c // 3)
        for px, py in zip(xs.tolist(), ys.tolist(), strict=True):
            pg.draw.line(surf, GRASS_TUFT, (px, py), (px - 1, py - h))
            pg.draw.line(surf, GRASS_TUFT, (px + 2, py), (px + 3, py - h + 1))

    def _draw_river(self, surf: Any, crossing_open: bool) -> None:
        river = self.spec.river
        if river is None:
            return
        pg, c = self._pg, self.cell
        rect = self._cell_rect(river.x, river.y, river.w, river.h)
        surf.fill(WATER, rect)
        pg.draw.line(surf, WATER_DARK, rect.topleft, rect.bottomleft, 2)
        pg.draw.line(surf, WATER_DARK, rect.topright, rect.bottomright, 2)
        # little waves, staggered every other row
        amp = max(1, c // 5)
        for cy in range(river.y, river.y + river.h, 2):
            shift = (cy // 2) % 2
            for cx in range(river.x + shift, river.x + river.w, 2):
                px, py = cx * c + c // 4, cy * c + c // 2
                pts = [(px + i, py - round(amp * math.sin(i / c * 2 * math.pi))) for i in range(c)]
                pg.draw.lines(surf, WATER_WAVE, False, pts, 1)
        crossing = self.spec.crossing
        if crossing is None:
            return
        if not crossing_open:  # the bridge's future place: a dashed outline on the water
            site = self._cell_rect(crossing.x, crossing.y, crossing.w, crossing.h)
            dash = max(2, c // 2)
            for px in range(site.left, site.right, 2 * dash):
                end = min(px + dash, site.right - 1)
                pg.draw.line(surf, WATER_WAVE, (px, site.top), (end, site.top))
                pg.draw.line(surf, WATER_WAVE, (px, site.bottom - 1), (end, site.bottom - 1))
            return
        # the bridge deck: one plank per column (perpendicular to the way across), two rails
        deck = self._cell_rect(crossing.x, crossing.y, crossing.w, crossing.h)
        surf.fill(PLANK, deck)
        for cx in range(crossing.x, crossing.x + crossing.w):
            r = self._cell_rect(cx, crossing.y, 1, crossing.h)
            pg.draw.line(surf, PLANK_LIGHT, (r.left + 1, r.top), (r.left + 1, r.bottom - 1))
            pg.draw.line(surf, PLANK_DARK, (r.right - 1, r.top), (r.right - 1, r.bottom - 1))
            for k in range(1, crossing.h):  # nail heads
                ny = r.top + k * c - c // 2
                pg.draw.circle(surf, PLANK_DARK, (r.left + c // 4, ny), max(1, c // 10))
                pg.draw.circle(surf, PLANK_DARK, (r.right - c // 4, ny), max(1, c // 10))
        rail = max(2, c // 3)
        surf.fill(PLANK_DARK, pg.Rect(deck.left, deck.top, deck.width, rail))
        surf.fill(PLANK_DARK, pg.Rect(deck.left, deck.bottom - rail, deck.width, rail))
        pg.draw.rect(surf, OUTLINE, deck, 1)

    def _draw_zone(self, surf: Any, name: str, display: str, zone_rect: Any) -> None:
        pg = self._pg
        kind = _glyph_kind(name, display)
        fill, border = ZONE_COLORS[kind]
        rect = self._cell_rect(zone_rect.x, zone_rect.y, zone_rect.w, zone_rect.h)
        radius = max(2, self.cell // 3)
        pg.draw.rect(surf, fill, rect, border_radius=radius)
        pg.draw.rect(surf, border, rect, 2, border_radius=radius)
        inner = rect.inflate(-4, -4)
        getattr(self, f"_glyph_{kind}")(surf, inner, zone_rect.w, zone_rect.h)

    def _tiles(self, rect: Any, nx: int, ny: int) -> list[Any]:
        """Split ``rect`` into nx x ny sub-rectangles (glyph slots)."""
        pg = self._pg
        out = []
        for j in range(ny):
            for i in range(nx):
                x0 = rect.left + rect.width * i // nx
                x1 = rect.left + rect.width * (i + 1) // nx
                y0 = rect.top + rect.height * j // ny
                y1 = rect.top + rect.height * (j + 1) // ny
                out.append(pg.Rect(x0, y0, x1 - x0, y1 - y0))
        return out

    def _glyph_wood(self, surf: Any, rect: Any, w: int, h: int) -> None:
        pg = self._pg
        n_x, n_y = max(1, min(3, w // 2)), max(1, min(3, h // 2))
        for k, r in enumerate(self._tiles(rect, n_x, n_y)):
            cx = r.centerx + (1 if k % 2 else -1)
            tw = max(2, r.width // 6)
            trunk = pg.Rect(cx - tw // 2, r.top + r.height * 3 // 5, tw, r.height * 2 // 5 - 1)
            surf.fill((110, 72, 38), trunk)
            rad = max(3, min(r.width, r.height) * 2 // 5)
            cy = r.top + r.height * 2 // 5 + 1
            pg.draw.circle(surf, (28, 88, 34), (cx, cy), rad)
            pg.draw.circle(surf, (46, 132, 50), (cx - rad // 4, cy - rad // 4), rad * 3 // 4)
            pg.draw.circle(surf, (88, 170, 80), (cx - rad // 3, cy - rad // 3), max(1, rad // 4))

    def _glyph_stone(self, surf: Any, rect: Any, w: int, h: int) -> None:
        pg = self._pg
        n_x, n_y = max(1, min(3, w // 2)), max(1, min(3, h // 2))
        for k, r in enumerate(self._tiles(rect, n_x, n_y)):
            r = r.inflate(-max(2, r.width // 5), -max(2, r.height // 3))
            r = r.move(0, r.height // 6 if k % 2 else -r.height // 8)
            pts = [
                (r.left, r.bottom),
                (r.left + r.width // 6, r.top + r.height // 3),
                (r.left + r.width // 2, r.top),
                (r.right - r.width // 6, r.top + r.height // 4),
                (r.right, r.bottom),
            ]
            pg.draw.polygon(surf, (112, 112, 110), pts)
            pg.draw.polygon(surf, (70, 70, 70), pts, 1)
            hi = [pts[1], pts[2], (r.centerx, r.top + r.height // 2)]
            pg.draw.polygon(surf, (190, 190, 186), hi)

    def _glyph_workbench(self, surf: Any, rect: Any, w: int, h: int) -> None:
        pg = self._pg
        r = rect.inflate(-rect.width // 6, -rect.height // 6)
        top_h = max(3, r.height // 6)
        leg = max(2, r.width // 10)
        table_top = r.top + r.height * 2 // 5
        wood, dark = (140, 94, 50), (88, 56, 26)
        surf.fill(dark, pg.Rect(r.left + leg, table_top, leg, r.bottom - table_top))
        surf.fill(dark, pg.Rect(r.right - 2 * leg, table_top, leg, r.bottom - table_top))
        top = pg.Rect(r.left, table_top, r.width, top_h)
        surf.fill(wood, top)
        pg.draw.rect(surf, dark, top, 1)
        # the anvil on the table
        ax0, ax1 = r.left + r.width // 5, r.right - r.width // 5
        aw = ax1 - ax0
        base_y = table_top
        body = [
            (ax0 - aw // 6, base_y - r.height // 3),  # horn tip
            (ax1, base_y - r.height // 3),
            (ax1, base_y - r.height // 5),
            (ax0 + aw * 3 // 4, base_y - r.height // 5),
            (ax0 + aw * 3 // 4 + aw // 8, base_y - 1),
            (ax0 + aw // 8, base_y - 1),
            (ax0 + aw // 4, base_y - r.height // 5),
            (ax0 + aw // 8, base_y - r.height // 5),
        ]
        pg.draw.polygon(surf, (64, 68, 78), body)
        pg.draw.polygon(surf, (26, 28, 34), body, 1)
        pg.draw.line(
            surf,
            (150, 156, 170),
            (ax0, base_y - r.height // 3 + 1),
            (ax1 - 1, base_y - r.height // 3 + 1),
        )

    def _glyph_iron(self, surf: Any, rect: Any, w: int, h: int) -> None:
        pg = self._pg
        self._glyph_stone_plain(surf, rect, w, h, (110, 112, 124), (64, 66, 76))
        rng = np.random.default_rng(w * 31 + h)
        n = max(4, w * h)
        xs = rng.integers(rect.left + 3, max(rect.left + 4, rect.right - 3), n)
        ys = rng.integers(rect.top + 3, max(rect.top + 4, rect.bottom - 3), n)
        rad = max(1, self.cell // 5)
        for k, (px, py) in enumerate(zip(xs.tolist(), ys.tolist(), strict=True)):
            color = (226, 150, 96) if k % 3 else (240, 214, 186)
            pg.draw.circle(surf, color, (px, py), rad + (k % 2))
            pg.draw.circle(surf, (120, 66, 36), (px, py), rad + (k % 2), 1)

    def _glyph_stone_plain(
        self, surf: Any, rect: Any, w: int, h: int, color: Color, edge: Color
    ) -> None:
        pg = self._pg
        n_x, n_y = max(1, min(2, w // 2)), max(1, min(2, h // 2))
        for r in self._tiles(rect, n_x, n_y):
            blob = r.inflate(-2, -2)
            pg.draw.ellipse(surf, color, blob)
            pg.draw.ellipse(surf, edge, blob, 1)

    def _glyph_bridge(self, surf: Any, rect: Any, w: int, h: int) -> None:
        pg = self._pg
        r = rect.inflate(-rect.width // 5, -rect.height // 3)
        n = 3
        ph = max(3, r.height // n)
        for k in range(n):
            off = (k % 2) * max(1, r.width // 10)
            p = pg.Rect(r.left + off, r.top + k * ph, r.width - r.width // 10, ph - 1)
            surf.fill(PLANK, p)
            pg.draw.rect(surf, PLANK_DARK, p, 1)
            pg.draw.line(surf, PLANK_LIGHT, (p.left + 2, p.top + 1), (p.right - 3, p.top + 1))
        # a rope around the stack
        rx = r.left + r.width * 2 // 5
        pg.draw.line(surf, (230, 214, 160), (rx, r.top - 1), (rx, r.top + n * ph - 1), 2)

    def _glyph_gold(self, surf: Any, rect: Any, w: int, h: int) -> None:
        pg = self._pg
        rad = max(3, min(rect.width, rect.height) // 2 - 1)
        center = rect.center
        pg.draw.circle(surf, (250, 204, 40), center, rad)
        pg.draw.circle(surf, (170, 120, 10), center, rad, max(1, rad // 5))
        pg.draw.circle(surf, (200, 150, 20), center, max(1, rad * 3 // 5), 1)
        shine = (center[0] - rad // 3, center[1] - rad // 3)
        pg.draw.circle(surf, (255, 246, 190), shine, max(1, rad // 4))

    def _glyph_other(self, surf: Any, rect: Any, w: int, h: int) -> None:
        pg = self._pg
        cx, cy = rect.center
        s = max(3, min(rect.width, rect.height) // 3)
        pts = [(cx, cy - s), (cx + s, cy), (cx, cy + s), (cx - s, cy)]
        pg.draw.polygon(surf, (240, 230, 250), pts)
        pg.draw.polygon(surf, (80, 50, 100), pts, 1)

    def _draw_label(self, surf: Any, text: str, zone_rect: Any) -> None:
        pg = self._pg
        rect = self._cell_rect(zone_rect.x, zone_rect.y, zone_rect.w, zone_rect.h)
        img = self.font_label.render(text, True, WHITE)
        tw, th = img.get_size()
        box = pg.Rect(0, 0, tw + 6, th + 2)
        box.centerx = rect.centerx
        box.bottom = rect.top - 1
        if box.top < 0:  # no room above: below the zone
            box.top = rect.bottom + 1
        box.clamp_ip(pg.Rect(0, 0, self.grid_w, self.grid_h))
        back = pg.Surface(box.size, pg.SRCALPHA)
        back.fill((0, 0, 0, 0))
        pg.draw.rect(back, (16, 18, 24, 190), back.get_rect(), border_radius=3)
        surf.blit(back, box.topleft)
        surf.blit(img, (box.left + 3, box.top + 1))

    def _hp_bar(self, surf: Any, cx: int, top: int, frac: float, width: int) -> None:
        pg = self._pg
        h = max(3, self.cell // 3)
        outer = pg.Rect(0, 0, width + 2, h + 2)
        outer.midtop = (cx, top)
        outer.clamp_ip(pg.Rect(0, 0, self.grid_w, self.grid_h))
        surf.fill(OUTLINE, outer)
        inner = outer.inflate(-2, -2)
        surf.fill(BAR_BG, inner)
        filled = round(inner.width * min(max(frac, 0.0), 1.0))
        if filled > 0:
            surf.fill(_hp_color(frac), pg.Rect(inner.left, inner.top, filled, inner.height))

    def _draw_enemy(self, surf: Any, ex: int, ey: int, ehp: int) -> None:
        pg, c = self._pg, self.cell
        enemy = self.spec.enemy
        assert enemy is not None
        cx, cy = self.cell_center(ex, ey)
        r = max(4, round(c * 1.05))
        if ehp > 0:
            body, dark = (214, 40, 44), (110, 14, 18)
            horn = max(2, r // 2)
            for side in (-1, 1):
                base = cx + side * r // 2
                pts = [(base - side * horn // 2, cy - r + 2), (base + side * horn // 2, cy - r + 2)]
                pts.append((base + side * horn // 2, cy - r - horn))
                pg.draw.polygon(surf, (240, 220, 190), pts)
                pg.draw.polygon(surf, dark, pts, 1)
            pg.draw.circle(surf, body, (cx, cy), r)
            pg.draw.circle(surf, dark, (cx, cy), r, max(1, r // 6))
            er = max(2, round(r * 0.3))
            pr = max(1, round(r * 0.14))
            for side in (-1, 1):
                e = (cx + side * round(r * 0.38), cy - round(r * 0.15))
                pg.draw.circle(surf, WHITE, e, er)
                pg.draw.circle(surf, (10, 10, 10), (e[0] - side, e[1] + 1), pr)
            mw = round(r * 0.5)
            my = cy + round(r * 0.45)
            pg.draw.line(surf, dark, (cx - mw, my), (cx + mw, my), max(1, r // 6))
            for tx in (cx - mw // 2, cx + mw // 2):
                pg.draw.polygon(surf, WHITE, [(tx - 2, my), (tx + 2, my), (tx, my + 3)])
            self._hp_bar(surf, cx, cy - r - max(2, r // 2) - c // 2 - 3, ehp / enemy.hp, 2 * c)
        else:
            stone, dark = (150, 150, 156), (70, 70, 78)
            tw, th = max(6, round(c * 1.4)), max(7, round(c * 1.7))
            tomb = pg.Rect(0, 0, tw, th)
            tomb.midbottom = (cx, cy + r)
            mound = pg.Rect(0, 0, tw + c // 2 + 2, max(3, c // 2))
            mound.midtop = (cx, tomb.bottom - mound.height // 2)
            pg.draw.ellipse(surf, (110, 80, 48), mound)
            pg.draw.rect(
                surf, stone, tomb, border_top_left_radius=tw // 2, border_top_right_radius=tw // 2
            )
            pg.draw.rect(
                surf, dark, tomb, 1, border_top_left_radius=tw // 2, border_top_right_radius=tw // 2
            )
            s = max(2, tw // 4)
            mx, my = tomb.centerx, tomb.centery + 1
            pg.draw.line(surf, dark, (mx - s, my - s), (mx + s, my + s), 2)
            pg.draw.line(surf, dark, (mx - s, my + s), (mx + s, my - s), 2)

    def _draw_agents(self, surf: Any, sim: EnvState, env: int) -> None:
        pg, c = self._pg, self.cell
        n = self.spec.n_agents
        xs = [int(v) for v in sim.x[env]]
        ys = [int(v) for v in sim.y[env]]
        r = max(4, round(c * 0.95))
        for a in range(n):
            cx, cy = self.cell_center(xs[a], ys[a])
            sharing = [b for b in range(n) if (xs[b], ys[b]) == (xs[a], ys[a])]
            if len(sharing) > 1:  # agents sharing a cell: side by side, centred on it
                k = sharing.index(a)
                cx += round((k - (len(sharing) - 1) / 2) * (2 * r + 2))
            color = AGENT_COLORS[a % len(AGENT_COLORS)]
            pg.draw.circle(surf, OUTLINE, (cx + 1, cy + 2), r)  # shadow
            pg.draw.circle(surf, color, (cx, cy), r)
            pg.draw.circle(surf, WHITE, (cx, cy), r, max(1, r // 5))
            label = self.font_agent.render(str(a), True, WHITE)
            shadow = self.font_agent.render(str(a), True, OUTLINE)
            lr = label.get_rect(center=(cx, cy + 1))
            surf.blit(shadow, lr.move(1, 1))
            surf.blit(label, lr)
            frac = float(sim.hp[env, a]) / self.spec.agent_hp
            self._hp_bar(surf, cx, cy - r - max(3, c // 3) - 3, frac, 2 * r - 2)

    # ---- the side panel ----------------------------------------------------------------------
    def _text(self, surf: Any, text: str, pos: tuple[int, int], color: Color = TEXT, font=None):
        img = (font or self.font).render(text, True, color)
        surf.blit(img, pos)
        return img.get_size()

    def _separator(self, surf: Any, x0: int, y: int) -> int:
        self._pg.draw.line(surf, PANEL_LINE, (x0, y + 5), (self.width - self.pad, y + 5))
        return y + 12

    def _panel_bar(self, surf: Any, x: int, y: int, w: int, frac: float) -> None:
        pg = self._pg
        h = self.font.get_height() - 2
        outer = pg.Rect(x, y + 1, w, h)
        surf.fill(BAR_BG, outer)
        filled = round((w - 2) * min(max(frac, 0.0), 1.0))
        if filled > 0:
            surf.fill(_hp_color(frac), pg.Rect(x + 1, y + 2, filled, h - 2))
        pg.draw.rect(surf, PANEL_LINE, outer, 1)

    def _draw_panel(self, surf: Any, sim: EnvState, env: int) -> None:
        pg = self._pg
        spec, line, pad = self.spec, self.line, self.pad
        x0 = self.grid_w + pad
        right = self.width - pad
        pg.draw.line(surf, PANEL_LINE, (self.grid_w, 0), (self.grid_w, self.height), 2)
        y = pad
        self._text(surf, f"dagcraft: {spec.name}", (x0, y), font=self.font_title)
        y += line + 2
        t = int(sim.t[env])
        self._text(surf, f"step {t} / {spec.episode_length}", (x0, y))
        if sim.num_envs > 1:
            self._text(surf, f"env {env}", (right - 50, y), TEXT_DIM)
        y = self._separator(surf, x0, y + line - 4)

        # inventory
        bits = int(sim.bits[env])
        self._text(surf, "Inventory", (x0, y), TEXT_DIM)
        y += line
        box = self.font.get_height() - 1
        for i, item in enumerate(spec.items):
            had = bool(bits >> i & 1)
            b = pg.Rect(x0 + 2, y, box, box)
            if had:
                pg.draw.rect(surf, TICK_BG, b, border_radius=3)
                tick = [
                    (b.left + box * 0.2, b.top + box * 0.55),
                    (b.left + box * 0.42, b.top + box * 0.78),
                    (b.left + box * 0.82, b.top + box * 0.25),
                ]
                pg.draw.lines(surf, WHITE, False, tick, 2)
            else:
                pg.draw.rect(surf, TEXT_DIM, b, 1, border_radius=3)
            self._text(surf, item, (x0 + box + 10, y + 1), TEXT if had else TEXT_DIM)
            y += line
        y = self._separator(surf, x0, y - 4)

        # agents: option, goal, HP
        for a in range(spec.n_agents):
            color = AGENT_COLORS[a % len(AGENT_COLORS)]
            rad = self.font.get_height() // 2
            pg.draw.circle(surf, color, (x0 + rad + 2, y + rad), rad)
            pg.draw.circle(surf, WHITE, (x0 + rad + 2, y + rad), rad, 1)
            self._text(surf, f"Agent {a}", (x0 + 2 * rad + 10, y + 1))
            zone = self._zone_at.get((int(sim.x[env, a]), int(sim.y[env, a])))
            if zone is not None:
                display = zone.display
                self._text(
                    surf, f"@ {display}", (x0 + 2 * rad + 80, y + 2), TEXT_DIM, self.font_small
                )
            y += line
            opt = spec.options[int(sim.options[env, a])].name
            self._text(surf, opt, (x0 + 12, y), color=_mix(color, WHITE, 0.45))
            goal = int(sim.goals[env, a])
            if goal >= 0:
                self._text(surf, f"-> {spec.targets[goal].display}", (right - 80, y + 1), TEXT_DIM)
            y += line
            hp = float(sim.hp[env, a])
            self._text(surf, "HP", (x0 + 12, y), TEXT_DIM)
            self._panel_bar(surf, x0 + 40, y, right - x0 - 90, hp / spec.agent_hp)
            self._text(surf, f"{hp:.0f}", (right - 40, y))
            y += line
        if spec.enemy is not None:
            y = self._separator(surf, x0, y - 4)
            ehp = int(sim.ehp[env])
            self._text(surf, spec.enemy.display, (x0, y), TEXT_DIM)
            if ehp > 0:
                self._text(
                    surf,
                    f"at ({int(sim.ex[env])}, {int(sim.ey[env])})",
                    (x0 + 80, y + 2),
                    TEXT_DIM,
                    self.font_small,
                )
            y += line
            self._text(surf, "HP", (x0 + 12, y), TEXT_DIM)
            if ehp > 0:
                self._panel_bar(surf, x0 + 40, y, right - x0 - 90, ehp / spec.enemy.hp)
                self._text(surf, f"{ehp}", (right - 40, y))
            else:
                self._text(surf, "defeated", (x0 + 40, y), (236, 110, 100))


def write_gif(frames: list[np.ndarray], path: str | Path, fps: int = 15) -> Path:
    """Write RGB frames as a looping animated GIF (Pillow); creates the parent folders.

    Pillow merges consecutive identical frames into one (their durations add up), so the file
    may hold fewer frames than given when some are repeated.
    """
    from PIL import Image

    if not frames:
        raise ValueError("no frames to write")
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.ascontiguousarray(f, dtype=np.uint8), "RGB") for f in frames]
    images[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=max(10, round(1000 / fps)),
        loop=0,
        optimize=True,
    )
    return path
