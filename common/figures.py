"""Figures a person looks at: written as PNG with matplotlib's Agg backend
(no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def env_figure(top: np.ndarray, depth_m: np.ndarray, title: str, out: Path, far: float) -> None:
    """Top view beside one depth frame (metres, near = dark)."""
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1, 1.4]})
    ax0.imshow(top)
    ax0.set_title("top view (start green, goal red, path blue)")
    ax0.axis("off")
    im = ax1.imshow(depth_m, cmap="viridis", vmin=0.0, vmax=far)
    ax1.set_title(f"depth camera {depth_m.shape[1]}x{depth_m.shape[0]}")
    ax1.axis("off")
    fig.colorbar(im, ax=ax1, fraction=0.03, label="depth (m)")
    fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def seed_spread(runs: list[list[tuple[int, float]]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Several runs' (step, value) curves on one grid -> (steps, mean, min, max).

    Distributed runs evaluate near, not at, the same steps (5,024 in one,
    5,056 in another, plus one at every resume), so each run is interpolated
    linearly onto every step any run evaluated at, within the range all cover."""
    curves, empty = [sorted(r) for r in runs], (np.empty(0),) * 4
    if not curves or not all(curves):
        return empty
    lo, hi = max(c[0][0] for c in curves), min(c[-1][0] for c in curves)
    steps = np.array(sorted({s for c in curves for s, _ in c if lo <= s <= hi}), dtype=float)
    if not len(steps):
        return empty
    values = np.array([np.interp(steps, [s for s, _ in c], [v for _, v in c]) for c in curves])
    return steps, values.mean(0), values.min(0), values.max(0)


def draw_curves(ax: plt.Axes, groups: dict[str, list[list[tuple[int, float]]]],
                baselines: dict[str, float] | None = None,
                partial: dict[str, list[tuple[int, float]]] | None = None) -> None:
    """Training curves (paper Fig. 5) on `ax`: per group the mean over its
    runs, with the min-max spread shaded in the mean's colour (`seed_spread`;
    left to itself matplotlib takes fills from a colour cycle of their own,
    so a band would wear the colour of another group's line); `partial` runs
    (unfinished) each as a thin dashed line of their own; baselines (greedy,
    say) as dashed horizontal lines."""
    for label, value in (baselines or {}).items():
        ax.axhline(value, ls="--", color="grey", lw=1)
        ax.annotate(label, (0, value), xycoords=("axes fraction", "data"), xytext=(4, 3),
                    textcoords="offset points", color="grey")
    for label, runs in sorted(groups.items()):
        steps, mean, low, high = seed_spread(runs)
        if not len(steps):
            continue
        (line,) = ax.plot(steps, mean, label=f"{label} (n={len(runs)})")
        if len(runs) > 1:
            ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2)
    for label, curve in sorted((partial or {}).items()):
        steps, values = zip(*sorted(curve))
        ax.plot(steps, values, ls="--", lw=1, marker=".", ms=5, label=label)


def curves_figure(groups: dict[str, list[list[tuple[int, float]]]], out: Path, ylabel: str, title: str,
                  baselines: dict[str, float] | None = None,
                  partial: dict[str, list[tuple[int, float]]] | None = None) -> None:
    """`draw_curves` as a PNG at `out`."""
    fig, ax = plt.subplots(figsize=(8, 5))
    draw_curves(ax, groups, baselines, partial)
    ax.set_xlabel("env steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def outcome_bars(rows: list[dict], out: Path, title: str) -> None:
    """Success / collision / timeout rates per policy (paper Fig. 6), one
    panel per environment."""
    envs = sorted({r["env"] for r in rows})
    fig, axes = plt.subplots(1, len(envs), figsize=(4.5 * len(envs), 4.2), squeeze=False)
    colours = {"success_rate": "tab:blue", "collision_rate": "tab:orange", "timeout_rate": "tab:green"}
    for ax, env in zip(axes[0], envs):
        mine = [r for r in rows if r["env"] == env]
        x = np.arange(len(mine))
        for i, (key, colour) in enumerate(colours.items()):
            ax.bar(x + (i - 1) * 0.27, [100 * r[key] for r in mine], 0.27, color=colour,
                   label=key.replace("_rate", ""))
        ax.set_xticks(x, [r["label"] for r in mine], rotation=30, ha="right")
        ax.set_ylim(0, 100)
        ax.set_ylabel("% of episodes")
        ax.set_title(f"environment {env}")
        ax.grid(axis="y", alpha=0.3)
    # one legend under the title, where it cannot hide a bar
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="upper center", bbox_to_anchor=(0.5, 0.93), ncol=3,
               frameon=False)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0, 1, 0.88))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def attention_figure(frames: np.ndarray, weights: np.ndarray | None, yaw_rate_deg: float, top: np.ndarray,
                     out: Path, title: str) -> None:
    """The T depth frames of one moment with their attention weights and the
    chosen yaw rate (paper Figs. 7-9), beside the top view."""
    t = len(frames)
    fig, axes = plt.subplots(1, t + 1, figsize=(3.2 * (t + 1), 3.4))
    axes[0].imshow(top)
    axes[0].axis("off")
    axes[0].set_title("top view")
    for i in range(t):
        axes[i + 1].imshow(frames[i], cmap="viridis", vmin=0, vmax=255)
        axes[i + 1].axis("off")
        w = "-" if weights is None else f"{weights[i]:.3f}"
        axes[i + 1].set_title(f"t-{t - 1 - i}: W = {w}")
    fig.suptitle(f"{title} - yaw rate {yaw_rate_deg:+.1f} deg/s")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


MOMENTS = ("straight", "turn", "near")


def attention_moment(agent, env, seed: int, moment: str, out: Path) -> str:
    """Fly one evaluation episode and draw the moment of it that is the most
    `straight` (smallest yaw rate), the sharpest `turn` or the `near`est to
    an obstacle (Figs. 7-9); returns the episode's outcome."""
    from navctl.common.algorithm.acting import AgentPolicy

    policy = AgentPolicy(agent)
    obs, _ = env.reset(seed=seed)
    record, done = [], False
    while not done:
        action = policy.act(obs)
        record.append((agent.window.copy(), policy.last.attention, float(action[0]), env.top_view(384)))
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    score = {"straight": lambda r: -abs(r[2]), "turn": lambda r: abs(r[2]),
             "near": lambda r: -float(np.percentile(r[0][-1], 5))}[moment]
    frames, weights, a, top = max(record[agent.window.shape[0] - 1:] or record, key=score)
    attention_figure(frames, weights, a * env.cfg.yaw_rate_max_deg, top, out,
                     f"{agent.cfg.algo.name} on {env.scene.key}, episode seed {seed}, {moment} ({info['outcome']})")
    return info["outcome"]


def flights_figure(top: np.ndarray, metres_per_px: float, flights: list, out: Path, title: str) -> None:
    """Evaluation episodes (`navctl.common.evaluation.Flight`) on the scene's
    top view, each step coloured by the sub-policy that flew it (one colour
    without a master); crashes end in a black x, arrivals in a dot."""
    half = len(top) * metres_per_px / 2
    colours = plt.get_cmap("tab10").colors
    fig, ax = plt.subplots(figsize=(8, 8.4))
    ax.imshow(top)
    counts: dict = {}
    for f in flights:
        cols, rows = (f.path[:, 0] + half) / metres_per_px, (half - f.path[:, 1]) / metres_per_px
        ends = f.starts[1:] + [len(f.path) - 1]
        for a, b, sub in zip(f.starts, ends, f.sub_policies):
            ax.plot(cols[a:b + 1], rows[a:b + 1], color=colours[(sub or 0) % 10], linewidth=1.3)
            counts[sub] = counts.get(sub, 0) + 1
        # an x is all edge: matplotlib warns when it is given an edge colour too
        shape, colour, size, edge = {"crash": ("x", "black", 60, None),
                                     "arrival": ("o", "white", 25, "black")}.get(f.outcome, ("s", "grey", 25, "black"))
        ax.scatter(cols[-1], rows[-1], marker=shape, c=colour, s=size, edgecolors=edge, zorder=3)
    total = sum(counts.values()) or 1
    for sub in sorted(counts, key=lambda k: -1 if k is None else k):
        ax.plot([], [], color=colours[(sub or 0) % 10], linewidth=3,
                label=("policy" if sub is None else f"sub-policy {sub}") + f": {counts[sub] / total:.0%} of the steps")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    ax.set_title(title, fontsize=10)
    ax.axis("off")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)


def time_curves_figure(runs: dict[str, list[tuple[float, float]]], target: float, out: Path, title: str) -> None:
    """Success rate against wall-clock minutes, one line per labelled run,
    with the target as a dashed line (`navctl bench time-to-success`)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, points in runs.items():
        if points:
            minutes, success = zip(*points)
            ax.plot(np.array(minutes) / 60.0, 100 * np.array(success), marker="o", label=label)
    ax.axhline(100 * target, color="grey", linestyle="--", linewidth=1, label=f"target {target:.0%}")
    ax.set_xlabel("wall-clock minutes")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def hierarchy_figure(history, out: Path, title: str) -> None:
    """How a hierarchical run's master shared out the flying over training
    (`navctl.learner.metrics.HierarchyHistory`): evaluation success and
    hand-overs (triangles: each sub-policy alone at each checkpoint); each
    sub-policy's share of the evaluation steps (dashed: of the last steps
    before crashes); its share of the transitions flown in training, beside
    the master's epsilon; the master's mean Q and loss."""
    colours = plt.get_cmap("tab10").colors
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharex=True)
    (success, flown), (data, master) = axes
    for a in history.alone:   # each checkpoint's sub-policies alone, beside the evaluations
        for k, rate in enumerate(a["alone"]):
            success.scatter(a["step"], 100 * rate, marker="^", s=22, color=colours[k % 10],
                            label=f"sub-policy {k} alone" if a is history.alone[0] else None)
    ev = history.evals
    steps = [e["step"] for e in ev]
    success.plot(steps, [100 * e["success_rate"] for e in ev], marker="o", color="black", label="success")
    success.set_ylabel("evaluation success (%)")
    success.set_ylim(0, 100)
    if history.alone:
        success.legend(fontsize=7, loc="upper left")
    switches = [(e["step"], e["sub_policy_switches"]) for e in ev if e.get("sub_policy_switches") is not None]
    if switches:   # evaluations written before hand-overs were counted have none
        hand = success.twinx()
        hand.plot(*zip(*switches), marker=".", color="tab:red")
        hand.set_ylabel("hand-overs per episode", color="tab:red")
    success.set_title("evaluations")

    def per_sub(ax, points: list[tuple[int, list[float] | None]], **style) -> None:
        points = [(s, v) for s, v in points if v]
        for k in range(max((len(v) for _, v in points), default=0)):
            ax.plot([s for s, _ in points], [100 * v[k] for _, v in points], color=colours[k % 10],
                    label=f"sub-policy {k}" if not style else None, **style)

    per_sub(flown, [(e["step"], e.get("sub_policy_share")) for e in ev])
    per_sub(flown, [(e["step"], e.get("sub_policy_share_before_crash")) for e in ev], ls="--", lw=1)
    flown.set_ylabel("% of evaluation steps")
    flown.set_title("who flies the evaluations (dashed: last steps before a crash)")
    tr = history.train
    per_sub(data, [(t["step"], t["data_share"]) for t in tr])
    eps = [(t["step"], t["epsilon"]) for t in tr if t.get("epsilon") is not None]
    if eps:
        data.plot(*zip(*[(s, 100 * e) for s, e in eps]), color="grey", ls=":", label="master epsilon")
    data.set_ylabel("% of transitions flown so far")
    data.set_title("who flies the training")
    q = [(t["step"], t["master_q"], t["master_loss"]) for t in tr if t.get("master_q") is not None]
    if q:
        s, qs, loss = zip(*q)
        master.plot(s, qs, color="tab:blue", label="mean Q")
        lax = master.twinx()
        lax.plot(s, loss, color="tab:orange", lw=1)
        lax.set_ylabel("TD loss", color="tab:orange")
    master.set_ylabel("master mean Q", color="tab:blue")
    master.set_title("the master's value estimates")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("env steps")
    for ax in (flown, data):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
