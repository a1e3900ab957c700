"""The chapter-7 report, computed from MCAP recordings only (``dagcraft report RUN_DIR...``).

Input: folders holding ``*.mcap`` recordings. A folder with recordings is one run (one seed);
its configuration label is its parent folder's name when it is called ``seed-N`` (what
``dagcraft experiment run`` writes: ``<out>/<experiment>/seed-<N>/``), else its own name. A
folder without recordings is searched one and two levels down, so the experiments' output
root, an experiment folder or single seed folders can be given.

What is read, per run (every segment, in order):

* ``TrainingStats`` (one per update): env steps, completion per subtask (over the learner's
  window of the last finished episodes), mean episode return, TD error mean and variance per
  agent, max/mean approx-KL, the KL early-stop flag, wall time;
* ``WeightVector`` (Mixing Board): the weights in force and lambda_t after each update;
* ``InventoryReport``: the staleness resets (agents whose trigger is ``TRIGGER_STALE``) and the
  env requests to the commander; ``CommanderQueryLog``: backend calls and distinct states asked;
* ``EpisodeSummary``: the number of finished episodes recorded.

Tables (rows and columns as in the thesis, one column per configuration, seeds aggregated):

* Table 8, first breakthrough: the env step of the first TrainingStats whose completion rate of
  the subtask is > 0;
* Table 9, stability: mean and peak of the per-update max-KL, KL early stops, staleness resets,
  commander requests and backend calls, final TD error (mean over the last 100 updates) and mean
  TD error (all updates) -- TD error = the learner's per-update mean TD error, averaged over
  agents;
* Table 10, steps to 90%: the env step of the first TrainingStats with completion >= 0.9 once at
  least ``min_episodes`` (100) episodes have finished (with fewer, one lucky episode reads as 100%).

Figures (PNG, matplotlib Agg), one per question as the thesis draws them (Figures 19-31;
``QUESTIONS``: sparse vs HRL vs Mixing, the Mixing Board's commanders, EMA on/off, base vs
adapter, reflection on/off, the semantic shift): the 2-4 configurations it compares, each in a
colour and line style of its own, on every subtask's completion and on the metrics that answer it
(reward, TD-error variance, max-KL with the 0.015 line); mean over seeds with a min-max band,
the legend right of the panels. A question with fewer than two of its runs in the data is
skipped, and said so. Beside them, Figure 20: the Mixing Board's weights in force, for the
configurations whose weights moved.
"""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dagcraft.proto import pb
from dagcraft.services.monitor.recorder import decode, read_messages, recording_files

KL_THRESHOLD = 0.015
"""The target-KL line drawn on the KL figure (thesis Table 7, delta = 0.015)."""
FINAL_UPDATES = 100
"""Table 9's "final TD error" averages the last this many updates (as the thesis)."""
MIN_EPISODES = 100
"""Table 10 counts a 90% crossing only once this many episodes have finished. Before the
learner's window (1,000) is full its rate covers every episode so far, which is no easier to
push over 90% than the last 1,000; only a handful of episodes would be noise. Waiting for a
full window instead would put every early crossing at ~0.8M steps (1,000 episodes of 800 steps
over 128 envs), whatever the run does."""

_SEED_DIR = re.compile(r"^seed-?(\d+)$")
_TOPICS = [
    "dagcraft/*/learner/stats",
    "dagcraft/*/commander/weights",
    "dagcraft/*/commander/query_log",
    "dagcraft/*/sim/*/inventory",
    "dagcraft/*/commander/assignment/*",
    "dagcraft/*/sim/*/episode",
]


@dataclass
class RunData:
    """What one recorded run (one seed) holds, as arrays over its updates."""

    path: Path
    label: str
    seed: str
    files: list[Path]
    subtasks: list[str] = field(default_factory=list)
    update: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    env_steps: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    episodes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    completion: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    goal: np.ndarray = field(default_factory=lambda: np.zeros(0))
    mean_return: np.ndarray = field(default_factory=lambda: np.zeros(0))
    td_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))
    td_var: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kl_max: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kl_mean: np.ndarray = field(default_factory=lambda: np.zeros(0))
    early_stop: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    wall_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    targets: list[str] = field(default_factory=list)
    weight_update: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    weights: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    shaping_lambda: np.ndarray = field(default_factory=lambda: np.zeros(0))
    interventions: int = 0
    staleness_resets: int = 0
    env_requests: int = 0
    backend_calls: int = 0
    states_asked: int = 0
    fallbacks: int = 0
    weight_queries: int = 0
    episodes_recorded: int = 0
    recording_s: float = 0.0

    @property
    def n_updates(self) -> int:
        return len(self.update)

    def weight_steps(self) -> np.ndarray:
        """Env steps at which each weight vector took effect (the update it names)."""
        if not len(self.weight_update):
            return np.zeros(0)
        lookup = dict(zip(self.update.tolist(), self.env_steps.tolist(), strict=True))
        last = int(self.env_steps[-1]) if len(self.env_steps) else 0
        return np.array([lookup.get(int(u) - 1, last) for u in self.weight_update], float)


def find_runs(paths: list[Path]) -> list[Path]:
    """Folders holding recordings: each given folder, else its children, else grandchildren."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_file() and p.suffix == ".mcap":
            out.append(p.parent)
        elif any(p.glob("*.mcap")):
            out.append(p)
        else:
            kids = sorted(d for d in p.glob("*/") if any(d.glob("*.mcap")))
            kids = kids or sorted(d for d in p.glob("*/*/") if any(d.glob("*.mcap")))
            out.extend(kids)
    seen, uniq = set(), []
    for d in out:
        if d.resolve() not in seen:
            seen.add(d.resolve())
            uniq.append(d)
    if not uniq:
        raise ValueError(f"no MCAP recordings under {', '.join(map(str, paths))}")
    return uniq


def label_of(run_dir: Path) -> tuple[str, str]:
    """(configuration label, seed) from the folder layout ``<label>/seed-<N>``."""
    m = _SEED_DIR.match(run_dir.name)
    if m:
        return run_dir.parent.name, m.group(1)
    return run_dir.name, "0"


def load_run(run_dir: Path) -> RunData:
    """Read one run's recordings (every segment, in order) into arrays."""
    label, seed = label_of(run_dir)
    files = recording_files(run_dir)
    run = RunData(path=run_dir, label=label, seed=seed, files=files)
    stats: list[pb.TrainingStats] = []
    vectors: list[pb.WeightVector] = []
    t_first, t_last = math.inf, -math.inf
    for f in files:
        for rec in read_messages(f, _TOPICS):
            t_first, t_last = min(t_first, rec.log_time_ns), max(t_last, rec.log_time_ns)
            msg = decode(rec)
            if isinstance(msg, pb.TrainingStats):
                stats.append(msg)
            elif isinstance(msg, pb.WeightVector):
                vectors.append(msg)
            elif isinstance(msg, pb.InventoryReport):
                run.env_requests += len(msg.env_ids)
                run.staleness_resets += sum(t == pb.TRIGGER_STALE for t in msg.triggers)
            elif isinstance(msg, pb.OptionAssignment):  # env answers the fallback gave
                run.fallbacks += sum(s == pb.SOURCE_FALLBACK for s in msg.sources)
            elif isinstance(msg, pb.CommanderQueryLog):
                if msg.kind == pb.CommanderQueryLog.KIND_WEIGHTS:
                    run.weight_queries += 1
                else:  # a cache hit answered without calling the backend
                    run.backend_calls += not msg.cache_hit
                    run.states_asked += msg.n_states
            elif isinstance(msg, pb.EpisodeSummary):
                run.episodes_recorded += 1
    if not stats:
        raise ValueError(f"{run_dir}: the recording holds no TrainingStats")
    run.recording_s = (t_last - t_first) / 1e9 if t_last > t_first else 0.0
    stats.sort(key=lambda s: s.update)
    run.subtasks = list(stats[0].subtasks)
    run.update = np.array([s.update for s in stats], np.int64)
    run.env_steps = np.array([s.env_steps for s in stats], np.int64)
    run.episodes = np.array([s.episodes for s in stats], np.int64)
    run.completion = np.array(
        [[dict(zip(s.subtasks, s.completion_rates, strict=True))[n] for n in run.subtasks]
         for s in stats], float)  # fmt: skip
    run.goal = np.array([s.goal_success_rate for s in stats], float)
    run.mean_return = np.array([s.mean_episode_return for s in stats], float)
    run.td_mean = np.array([np.mean(s.td_error_mean) if s.td_error_mean else np.nan for s in stats])
    run.td_var = np.array([np.mean(s.td_error_var) if s.td_error_var else np.nan for s in stats])
    run.kl_max = np.array([s.approx_kl_max for s in stats], float)
    run.kl_mean = np.array([s.approx_kl_mean for s in stats], float)
    run.early_stop = np.array([s.early_stop for s in stats], bool)
    run.wall_s = np.array([s.wall_s for s in stats], float)
    if vectors:
        vectors.sort(key=lambda v: v.update)
        run.targets = list(vectors[0].subtasks)
        run.weight_update = np.array([v.update for v in vectors], np.int64)
        run.weights = np.array([list(v.ema_weights) for v in vectors], float)
        run.shaping_lambda = np.array([v.shaping_lambda for v in vectors], float)
        run.interventions = len({v.intervention_id for v in vectors if v.intervention_id})
    return run


# ---- per-run numbers ----------------------------------------------------------------------------
def first_step(run: RunData, subtask: str, threshold: float, strict: bool,
               min_episodes: int = 0) -> int | None:  # fmt: skip
    """Env step of the first update whose completion of ``subtask`` is > (strict) or >=
    ``threshold``, counting only updates with at least ``min_episodes`` finished episodes."""
    j = run.subtasks.index(subtask)
    c = run.completion[:, j]
    hit = (c > threshold) if strict else (c >= threshold)
    hit &= run.episodes >= min_episodes
    idx = np.flatnonzero(hit)
    return int(run.env_steps[idx[0]]) if len(idx) else None


def breakthrough(run: RunData) -> dict[str, int | None]:
    """Table 8 for one run: first env step with a completion rate > 0, per subtask."""
    return {s: first_step(run, s, 0.0, strict=True) for s in run.subtasks}


def steps_to(
    run: RunData, level: float = 0.9, min_episodes: int = MIN_EPISODES
) -> dict[str, int | None]:
    """Table 10 for one run: first env step with completion >= ``level``, per subtask."""
    return {
        s: first_step(run, s, level, strict=False, min_episodes=min_episodes) for s in run.subtasks
    }


def stability(run: RunData, final_updates: int = FINAL_UPDATES) -> dict[str, float]:
    """Table 9 for one run."""
    return {
        "updates": run.n_updates,
        "kl_max_mean": float(np.mean(run.kl_max)),
        "kl_max_peak": float(np.max(run.kl_max)),
        "kl_early_stops": int(run.early_stop.sum()),
        "staleness_resets": run.staleness_resets,
        "env_requests": run.env_requests,
        "backend_calls": run.backend_calls + run.weight_queries,
        "states_asked": run.states_asked,
        "fallbacks": run.fallbacks,
        "td_final": float(np.nanmean(run.td_mean[-final_updates:])),
        "td_mean": float(np.nanmean(run.td_mean)),
        "td_var_mean": float(np.nanmean(run.td_var)),
        "td_var_peak": float(np.nanmax(run.td_var)),
        "interventions": run.interventions,
        "env_steps": int(run.env_steps[-1]),
        "wall_s": float(run.wall_s[-1]),
        "final_goal": float(run.goal[-1]),
        "final_return": float(run.mean_return[-1]),
    }


# ---- aggregation and formatting ---------------------------------------------------------------
def group_runs(runs: list[RunData]) -> dict[str, list[RunData]]:
    groups: dict[str, list[RunData]] = defaultdict(list)
    for r in runs:
        groups[r.label].append(r)
    return dict(groups)


def fmt_steps(v: float | None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    if v >= 1e6:
        return f"{v / 1e6:.2f}M"
    if v >= 1e3:
        return f"{v / 1e3:.1f}k"
    return f"{v:.0f}"


def step_cell(values: list[int | None]) -> str:
    """Mean over the seeds that got there, the range when several did, and k/n when some
    never did ("—" = no seed reached it within the budget)."""
    got = [v for v in values if v is not None]
    if not got:
        return "—"
    cell = fmt_steps(float(np.mean(got)))
    if len(got) > 1 and min(got) != max(got):
        cell += f" ({fmt_steps(min(got))}–{fmt_steps(max(got))})"
    if len(got) < len(values):
        cell += f" [{len(got)}/{len(values)} seeds]"
    return cell


def num_cell(values: list[float], fmt: str) -> str:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    if not vals:
        return "—"
    cell = format(float(np.mean(vals)), fmt)
    if len(vals) > 1 and format(min(vals), fmt) != format(max(vals), fmt):
        cell += f" ({format(min(vals), fmt)}–{format(max(vals), fmt)})"
    return cell


def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def compute_tables(groups: dict[str, list[RunData]], min_episodes: int = MIN_EPISODES) -> dict:
    """Every number of Tables 8-10 per configuration and seed (JSON-able)."""
    out: dict = {"configs": list(groups), "table8": {}, "table9": {}, "table10": {}, "runs": []}
    for label, runs in groups.items():
        out["table8"][label] = [breakthrough(r) for r in runs]
        out["table9"][label] = [stability(r) for r in runs]
        out["table10"][label] = [steps_to(r, 0.9, min_episodes) for r in runs]
        for r in runs:
            out["runs"].append({
                "config": label, "seed": r.seed, "path": str(r.path),
                "files": [f.name for f in r.files], "updates": r.n_updates,
                "env_steps": int(r.env_steps[-1]), "wall_s": float(r.wall_s[-1]),
                "recording_s": r.recording_s, "episodes_recorded": r.episodes_recorded,
            })  # fmt: skip
    return out


_T9_ROWS = [
    ("Mean max D_KL", "kl_max_mean", ".4f"),
    ("Peak max D_KL", "kl_max_peak", ".3f"),
    ("KL early-stop triggers", "kl_early_stops", ".0f"),
    ("Updates", "updates", ".0f"),
    ("Staleness resets (total)", "staleness_resets", ".0f"),
    ("Commander requests (env-level)", "env_requests", ".0f"),
    ("Commander backend calls", "backend_calls", ".0f"),
    ("Distinct states asked", "states_asked", ".0f"),
    ("Commander fallbacks (env answers)", "fallbacks", ".0f"),
    ("Mixing Board interventions", "interventions", ".0f"),
    (f"Final TD error (last {FINAL_UPDATES} updates)", "td_final", ".4f"),
    ("Mean TD error (all updates)", "td_mean", ".4f"),
    ("Mean TD-error variance", "td_var_mean", ".4f"),
    ("Peak TD-error variance", "td_var_peak", ".4f"),
    ("Final goal rate (last window)", "final_goal", ".3f"),
    ("Env steps", "env_steps", ".3g"),
    ("Learner wall time (s)", "wall_s", ".0f"),
]


def markdown_tables(tables: dict, subtasks: list[str]) -> dict[str, str]:
    configs = tables["configs"]
    t8 = [[s] + [step_cell([r[s] for r in tables["table8"][c]]) for c in configs] for s in subtasks]
    t10 = [
        [s] + [step_cell([r[s] for r in tables["table10"][c]]) for c in configs] for s in subtasks
    ]
    t9 = [[name] + [num_cell([r[key] for r in tables["table9"][c]], fmt) for c in configs]
          for name, key, fmt in _T9_ROWS]  # fmt: skip
    header = ["Subtask", *configs]
    return {
        "table8": md_table(header, t8),
        "table9": md_table(["Metric", *configs], t9),
        "table10": md_table(header, t10),
    }


# ---- figures ---------------------------------------------------------------------------------------
def _band(xs: list[np.ndarray], ys: list[np.ndarray], points: int = 300):
    """Mean and min-max of several seeds' curves on one grid of env steps (a seed contributes
    only within its own range)."""
    top = max(float(x[-1]) for x in xs)
    grid = np.linspace(0.0, top, points)
    stack = np.full((len(xs), points), np.nan)
    for i, (x, y) in enumerate(zip(xs, ys, strict=True)):
        inside = (grid >= x[0]) & (grid <= x[-1])
        stack[i, inside] = np.interp(grid[inside], x, y)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return grid, np.nanmean(stack, 0), np.nanmin(stack, 0), np.nanmax(stack, 0)


def _plot_band(ax, xs, ys, label, color, linestyle="-", gid=None):
    grid, mean, lo, hi = _band(xs, ys)
    (line,) = ax.plot(grid, mean, color=color, ls=linestyle, lw=1.3, label=label)
    line.set_gid(gid)
    if len(xs) > 1:
        ax.fill_between(grid, lo, hi, color=color, alpha=0.18, lw=0)
    return line


def _colors(n: int):
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    return [cmap(i % 10) for i in range(n)]


LINESTYLES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 3)), (0, (8, 3)))
"""One per line of a figure, beside a colour of its own: lines stay apart in grey print too."""


def _styles(n: int) -> list[tuple]:
    """(colour, line style) for n lines, every pair distinct (n <= 7)."""
    if n > len(LINESTYLES):
        raise ValueError(f"{n} lines in one figure: at most {len(LINESTYLES)}")
    return list(zip(_colors(n), LINESTYLES[:n], strict=False))


def _steps_axis(ax):
    ax.set_xlabel("env steps")
    ax.ticklabel_format(axis="x", style="sci", scilimits=(6, 6))
    ax.grid(alpha=0.3)


# ---- one figure per question (thesis Figures 19-31) ---------------------------------------------
@dataclass(frozen=True)
class Question:
    """One comparison the thesis draws, as one figure: the runs it compares (experiment names,
    i.e. the labels of ``label_of``, 2-4 of them) on every subtask's completion and on the
    ``metrics`` that answer it."""

    name: str
    """The PNG's file stem (``q_<name>.png``)."""
    title: str
    """The figure's title: the question, in words."""
    labels: tuple[str, ...]
    metrics: tuple[str, ...] = ("reward",)
    """Panels after the completion ones: ``reward``, ``td_var``, ``kl``."""
    thesis: str = ""
    """The thesis figures it corresponds to."""


QUESTIONS: tuple[Question, ...] = (
    Question("sparse_hrl_mixing", "Does a commander get the agents past sparse MAPPO's stall?",
             ("sparse", "hrl_oracle", "mixing_scripted"), ("reward",), "Figures 19, 21"),
    Question("mixing_commanders", "Mixing Board: scripted weights or an LLM's?",
             ("mixing_scripted", "mixing_hf_smollm2", "mixing_ollama_qwen", "mixing_openai"),
             ("reward",), "Figures 19, 21"),
    Question("ema", "Eager trigger: does smoothing the Mixing Board's weights (EMA) matter?",
             ("mixing_scripted_eager", "mixing_scripted_eager_per_reply", "mixing_noema_eager"),
             ("td_var", "reward"),
             "Figures 27-29"),
    Question("adapter", "HRL: does the fine-tuned adapter make SmolLM2 a commander like the oracle?",
             ("hrl_oracle", "hrl_smollm2_base_refl", "hrl_smollm2_adapter_refl",
              "hrl_smollm2_general_check_refl"), ("reward", "td_var", "kl"), "Figures 22-26"),
    Question("reflection", "HRL + SmolLM2: does reflection change the run?",
             ("hrl_smollm2_base_refl", "hrl_smollm2_base_norefl", "hrl_smollm2_adapter_refl",
              "hrl_smollm2_adapter_norefl"), ("reward", "kl"), "Figures 22-25"),
    Question("qwen7b", "HRL + qwen2.5:7b: base or QLoRA, reflection on or off?",
             ("hrl_qwen7b_refl", "hrl_qwen7b_norefl", "hrl_qwen7b_qlora_refl",
              "hrl_qwen7b_qlora_norefl"), ("reward", "td_var", "kl"), "Figures 22-26"),
    Question("shift_hf", "Semantic shift with SmolLM2: does renaming a target hurt?",
             ("mixing_shift_furnace", "mixing_shift_furnace_hf", "mixing_shift_zylorg_hf"),
             ("reward",), "Figures 30, 31"),
    Question("shift_ollama", "Semantic shift with qwen2.5:7b: does renaming a target hurt?",
             ("mixing_shift_furnace", "mixing_shift_furnace_ollama", "mixing_shift_zylorg_ollama"),
             ("reward",), "Figures 30, 31"),
)  # fmt: skip
"""The questions ``dagcraft report`` draws, each as its own figure when at least two of its
runs are in the data (experiment names in ``experiments/*.yaml``)."""

_METRICS = {
    "reward": ("mean episode return", lambda r: r.mean_return, "linear"),
    "td_var": ("TD-error variance", lambda r: r.td_var, "log"),
    "kl": ("max approx-KL per update", lambda r: r.kl_max, "linear"),
}


def question_figure(q: Question, groups: dict[str, list[RunData]], subtasks: list[str]):
    """The figure of question ``q`` (a matplotlib Figure, not saved), or None when fewer than
    two of its runs are in ``groups``. One panel per subtask's completion, then one per metric;
    one line per configuration (mean over seeds, min-max band), the same colour and line style
    in every panel; the legend right of the panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    present = [label for label in q.labels if label in groups]
    if len(present) < 2:
        return None
    for m in q.metrics:
        if m not in _METRICS:
            raise ValueError(f"question {q.name}: unknown metric {m!r} (one of {list(_METRICS)})")
    panels = [("completion", s) for s in subtasks] + [(m, None) for m in q.metrics]
    rows = math.ceil(len(panels) / 5)
    cols = math.ceil(len(panels) / rows)
    fig, axes = plt.subplots(rows, cols, figsize=(2.75 * cols + 2.2, 2.4 * rows + 0.7), sharex=True,
                             squeeze=False, layout="constrained")  # fmt: skip
    styles = dict(zip(present, _styles(len(present)), strict=True))
    handles = {}
    for k, (kind, subtask) in enumerate(panels):
        ax = axes[k // cols][k % cols]
        for label in present:
            runs = groups[label]
            color, ls = styles[label]
            if kind == "completion":
                have = [r for r in runs if subtask in r.subtasks]
                if not have:
                    continue
                ys = [r.completion[:, r.subtasks.index(subtask)] for r in have]
            else:
                have, ys = runs, [_METRICS[kind][1](r) for r in runs]
            n = len(have)
            name = f"{label} ({n} seed{'s' if n > 1 else ''})"
            handles[label] = _plot_band(ax, [r.env_steps for r in have], ys, name, color, ls,
                                        gid=f"config:{label}")  # fmt: skip
        if kind == "completion":
            ax.set_title(f"completion: {subtask}", fontsize=9)
            ax.set_ylim(-0.03, 1.03)
        else:
            title, _, scale = _METRICS[kind]
            ax.set_title(title, fontsize=9)
            ax.set_yscale(scale)
            if kind == "kl":
                ref = ax.axhline(KL_THRESHOLD, color="0.35", ls=(0, (2, 2)), lw=0.8)
                ref.set_gid("reference")  # the early-stop threshold, not a configuration
                ax.annotate(f"target KL {KL_THRESHOLD}", (0.01, KL_THRESHOLD), fontsize=7,
                            xycoords=("axes fraction", "data"), va="bottom", color="0.35")  # fmt: skip
        _steps_axis(ax)
        ax.tick_params(labelsize=7)
        if k < len(panels) - cols:
            ax.set_xlabel("")
    for k in range(len(panels), rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.legend([handles[lb] for lb in present if lb in handles],
               [handles[lb].get_label() for lb in present if lb in handles],
               loc="outside right upper", fontsize=8, frameon=False,
               title="configuration\n(mean, min-max band)", title_fontsize=8)  # fmt: skip
    refs = f" (thesis {q.thesis})" if q.thesis else ""
    fig.suptitle(q.title + refs, fontsize=11)
    return fig


def weights_figure(groups: dict[str, list[RunData]]):
    """Thesis Figure 20: the Mixing Board's weights in force, one panel per configuration whose
    weights moved (a commander that never intervened draws flat lines: left out); one line per
    target. None when no configuration's weights moved."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    moved = {}
    for label, runs in groups.items():
        runs = [r for r in runs if len(r.weight_update)]
        if runs and any(float(np.ptp(r.weights, axis=0).max()) > 1e-6 for r in runs):
            moved[label] = runs
    if not moved:
        return None
    fig, axes = plt.subplots(len(moved), 1, figsize=(9, 2.6 * len(moved) + 0.6), squeeze=False,
                             layout="constrained")  # fmt: skip
    for ax, (label, runs) in zip(axes[:, 0], moved.items(), strict=True):
        targets = runs[0].targets
        for j, (t, (color, ls)) in enumerate(zip(targets, _styles(len(targets)), strict=True)):
            _plot_band(ax, [r.weight_steps() for r in runs], [r.weights[:, j] for r in runs], t,
                       color, ls, gid=f"target:{t}")  # fmt: skip
        n = len(runs)
        ax.set_title(f"{label} ({n} seed{'s' if n > 1 else ''}): weights in force", fontsize=9)
        ax.set_ylabel("weight")
        _steps_axis(ax)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    fig.suptitle("What weights did the Mixing Board put on each target? (thesis Figure 20)",
                 fontsize=11)  # fmt: skip
    return fig


def draw_figures(groups: dict[str, list[RunData]], out: Path, subtasks: list[str],
                 questions: tuple[Question, ...] = QUESTIONS) -> tuple[dict[str, Path], list[str]]:  # fmt: skip
    """One PNG per question with at least two of its runs in ``groups`` (``q_<name>.png``) and
    the weights figure; returns (name -> path, the lines saying which questions were skipped
    and why). Each skipped question is also printed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    figs: dict[str, Path] = {}
    skipped: list[str] = []

    def save(fig, name):
        path = out / f"{name}.png"
        fig.savefig(path, dpi=80)
        plt.close(fig)
        figs[name] = path

    for q in questions:
        fig = question_figure(q, groups, subtasks)
        if fig is None:
            have = [label for label in q.labels if label in groups]
            missing = [label for label in q.labels if label not in groups]
            line = (f"skipped figure q_{q.name} ({q.title}): needs two of its runs, "
                    f"have {', '.join(have) or 'none'}; absent: {', '.join(missing)}")  # fmt: skip
            print(line)
            skipped.append(line)
            continue
        save(fig, f"q_{q.name}")
    fig = weights_figure(groups)
    if fig is not None:
        save(fig, "weights")
    return figs, skipped


# ---- the report ------------------------------------------------------------------------------------
def build_report(paths: list[Path], out: Path, *, title: str = "dagcraft experiments report",
                 min_episodes: int = MIN_EPISODES, suites: list[Path] | None = None,
                 questions: tuple[Question, ...] = QUESTIONS) -> Path:  # fmt: skip
    """Read the recordings, write ``report.md``, ``report.json`` and the PNGs under ``out``
    (one per question of ``questions`` whose runs are there); ``suites``: ``dagcraft bench
    suite`` results, drawn as the world-suite section."""
    out = Path(out)
    if not paths:  # a report of suite results only
        return build_suite_report(suites or [], out, title=title)
    runs = [load_run(d) for d in find_runs(list(paths))]
    groups = group_runs(runs)
    subtasks = list(dict.fromkeys(s for r in runs for s in r.subtasks))
    tables = compute_tables(groups, min_episodes)
    md = markdown_tables(tables, subtasks)
    figs, skipped = draw_figures(groups, out, subtasks, questions)
    (out / "report.json").write_text(json.dumps(tables, indent=1))
    run_rows = [[r["config"], r["seed"], str(r["updates"]), fmt_steps(r["env_steps"]),
                 f"{r['wall_s']:.0f}", f"{r['recording_s']:.0f}", ", ".join(r["files"])]
                for r in tables["runs"]]  # fmt: skip
    parts = [
        f"# {title}",
        "",
        "Computed by `dagcraft report` from the MCAP recordings alone; one column per "
        "configuration, mean over seeds with the (min–max) range when several seeds ran and differ; "
        "`[k/n seeds]` when only k of n seeds got there, `—` when none did within the budget.",
        "",
        "## Runs",
        "",
        md_table(
            ["config", "seed", "updates", "env steps", "learner wall s", "recording s", "files"],
            run_rows,
        ),
        "",
        "## Table 8: first breakthrough (env step of the first update with completion > 0)",
        "",
        md["table8"],
        "",
        "## Table 9: KL, staleness, commander queries, TD error",
        "",
        md["table9"],
        "",
        "TD error: the learner's per-update mean TD error, averaged over agents. Commander "
        "requests: env-level requests in the recorded inventory reports; backend calls: recorded "
        "commander query logs (one per answered batch or weight query).",
        "",
        f"## Table 10: steps to 90% completion (after {min_episodes} finished episodes)",
        "",
        md["table10"],
        "",
        "## Figures",
        "",
    ]
    by_name = {f"q_{q.name}": q for q in questions}
    for name, path in figs.items():
        q = by_name.get(name)
        if q is None:  # the weights figure
            caption = "Mixing Board weights in force after each update (Figure 20)"
        else:
            caption = f"{q.title} ({q.thesis})" if q.thesis else q.title
        parts += [f"### {caption}", "", f"![{name}]({path.name})", ""]
    if skipped:
        parts += ["Not drawn (fewer than two of the compared runs in the data):", ""]
        parts += [f"- {line.removeprefix('skipped figure ')}" for line in skipped] + [""]
    if suites:
        parts += suite_section(load_suite(suites), out)
    report = out / "report.md"
    report.write_text("\n".join(parts))
    return report


def suite_section(results: list[dict], out: Path) -> list[str]:
    png = draw_suite(results, Path(out) / "suite.png")
    return ["## The world suite (`dagcraft bench suite`)", "",
            "Steps to 90% goal over the last 1,000 episodes (first goal, fresh-episode goal rate); "
            "`—`: not within the run's budget.", "", suite_markdown(results), "",
            f"![suite]({png.name})", ""]  # fmt: skip


def build_suite_report(suites: list[Path], out: Path, *, title: str) -> Path:
    if not suites:
        raise ValueError("nothing to report: give run folders or --suite results")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = out / "report.md"
    report.write_text("\n".join([f"# {title}", "", *suite_section(load_suite(suites), out)]))
    return report


# ---- the world suite (dagcraft bench suite results) --------------------------------------------
def load_suite(paths: list[Path]) -> list[dict]:
    """``dagcraft bench suite --out`` JSON files, one per commander/config."""
    out = []
    for p in paths:
        data = json.loads(Path(p).read_text())
        if data.get("benchmark") != "suite":
            raise ValueError(f"{p}: not a `dagcraft bench suite` result")
        out.append(data)
    return out


def suite_label(result: dict) -> str:
    """ "HRL + oracle", "Mixing + scripted", "Sparse": the mode and who commanded."""
    mode = {"hrl": "HRL", "mixing": "Mixing", "sparse": "Sparse"}.get(
        result["mode"], result["mode"]
    )
    backend = result.get("backend", "")
    return mode if result["mode"] == "sparse" or not backend else f"{mode} + {backend}"


def _world_label(row: dict) -> str:
    return Path(row["file"]).stem if row.get("file") else row["world"]


def suite_markdown(results: list[dict]) -> str:
    """One row per world, one column per result: steps to 90% goal (first goal, fresh-episode
    goal rate); '—' where the goal was not reached within the budget."""
    worlds = list(dict.fromkeys(_world_label(r) for res in results for r in res["runs"]))
    meta = {_world_label(r): r for res in results for r in res["runs"]}
    header = ["world", "agents", "layers", "traps", *(suite_label(r) for r in results)]
    rows = []
    for w in worlds:
        m = meta[w]
        cells = [w, str(m["agents"]), str(m["depth"]), str(m["traps"])]
        for res in results:
            runs = [r for r in res["runs"] if _world_label(r) == w]
            if not runs:
                cells.append("")
                continue
            g90 = [r["steps_to_goal90"] for r in runs]
            first = [r["steps_to_first_goal"] for r in runs]
            ev = [r["goal_eval_rate"] for r in runs if r["goal_eval_rate"] is not None]
            cell = step_cell(g90)
            cell += f" (first {step_cell(first)}" + (f", fresh {np.mean(ev):.2f})" if ev else ")")
            cells.append(cell)
        rows.append(cells)
    summary = ["**goal90 reached**", "", "", ""] + [
        f"**{res['summary']['goal90_reached']}/{res['summary']['runs']}**" for res in results
    ]
    return md_table(header, [*rows, summary])


def draw_suite(results: list[dict], out: Path) -> Path:
    """Steps to 90% goal per world (log scale), one bar per result; a hatched bar at the
    budget where a run never got there."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    worlds = list(dict.fromkeys(_world_label(r) for res in results for r in res["runs"]))
    fig, ax = plt.subplots(figsize=(max(7, 0.9 * len(worlds) + 2), 3.8))
    width = 0.8 / max(1, len(results))
    colors = _colors(len(results))
    for i, res in enumerate(results):
        xs, ys, missed = [], [], []
        for j, w in enumerate(worlds):
            runs = [r for r in res["runs"] if _world_label(r) == w]
            if not runs:
                continue
            got = [r["steps_to_goal90"] for r in runs if r["steps_to_goal90"] is not None]
            x = j - 0.4 + width * (i + 0.5)
            if got:
                xs.append(x)
                ys.append(float(np.mean(got)))
            else:
                missed.append(x)
        ax.bar(xs, ys, width, color=colors[i], label=suite_label(res))
        if missed:
            ax.bar(missed, [res["max_steps"]] * len(missed), width, color="none",
                   edgecolor=colors[i], hatch="//", linewidth=0.8)  # fmt: skip
    ax.set_xticks(range(len(worlds)))
    ax.set_xticklabels(worlds, rotation=35, ha="right", fontsize=7)
    ax.set_yscale("log")
    ax.set_ylabel("env steps to 90% goal")
    ax.set_title("Which commander gets every world of the suite to its goal, and how fast?")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
