#!/usr/bin/env python3
"""Learning curves of a `dynamite train` run (metrics.jsonl) as PNG files.

Usage: python3 tools/plot_training.py runs/<run>/metrics.jsonl docs/<prefix>
Writes <prefix>_episode.png (return, episode length, tracking error, timeout fraction),
<prefix>_terms.png (each reward term's mean episode sum) and <prefix>_speed.png (env steps/s and
the split of iteration time into simulation, inference and update).

       python3 tools/plot_training.py --compare docs/<name>.png [--from M] LABEL=metrics.jsonl ...
Overlays the episode curves of several runs against env steps (e.g. two encoders at equal env
steps) in one figure, from M million env steps on if given (e.g. forks of one run). Needs
matplotlib.
"""
import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def load(path):
    rows = [json.loads(line) for line in open(path) if line.strip()]
    return [r for r in rows if r["episode"]["episodes"] > 0]


def series(rows, key):
    xs, ys = [], []
    for r in rows:
        v = r["episode"].get(key)
        if v is not None:
            xs.append(r["env_steps"] / 1e6)
            ys.append(v)
    return xs, ys


def main(path, prefix):
    rows = load(path)
    # Runs with a randomization curriculum also show its scale (a top-level key of each line).
    curriculum = any("randomization_scale" in r for r in rows)
    fig, axes = plt.subplots(2, 3 if curriculum else 2, figsize=(16 if curriculum else 11, 7))
    panels = list(axes.flat)
    for ax, (key, label) in zip(panels, EPISODE_PANELS):
        ax.plot(*series(rows, key), lw=1)
        ax.set_title(label, fontsize=10)
    if curriculum:
        xs = [r["env_steps"] / 1e6 for r in rows if "randomization_scale" in r]
        panels[4].plot(xs, [r["randomization_scale"] for r in rows if "randomization_scale" in r], lw=1)
        panels[4].set_title("randomization curriculum scale (1 = the task's full ranges)", fontsize=10)
        panels[5].plot(*series(rows, "diverged"), lw=1)
        panels[5].set_title("diverged episodes per iteration", fontsize=10)
    for ax in panels:
        ax.set_xlabel("env steps (millions)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(f"{prefix}_episode.png", dpi=110)

    terms = sorted({k for r in rows for k in r["episode"]["terms"]})
    fig, axes = plt.subplots((len(terms) + 3) // 4, 4, figsize=(14, 2.6 * ((len(terms) + 3) // 4)))
    for ax, term in zip(axes.flat, terms):
        xs = [r["env_steps"] / 1e6 for r in rows if term in r["episode"]["terms"]]
        ys = [r["episode"]["terms"][term] for r in rows if term in r["episode"]["terms"]]
        ax.plot(xs, ys, lw=1)
        ax.set_title(term, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(terms):]:
        ax.axis("off")
    fig.suptitle("weighted episode sum of each reward term vs env steps (millions)", fontsize=10)
    fig.tight_layout()
    fig.savefig(f"{prefix}_terms.png", dpi=110)

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
    xs = [r["env_steps"] / 1e6 for r in rows]
    axes[0].plot(xs, [r["env_steps_per_s"] for r in rows], lw=1)
    axes[0].set_title("env steps per second (whole iteration)", fontsize=10)
    for key, label in [("time_sim_s", "simulation"), ("time_inference_s", "inference"), ("time_update_s", "PPO update")]:
        axes[1].plot(xs, [r[key] for r in rows], lw=1, label=label)
    axes[1].set_title("seconds per iteration", fontsize=10)
    axes[1].legend()
    for ax in axes:
        ax.set_xlabel("env steps (millions)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(f"{prefix}_speed.png", dpi=110)


EPISODE_PANELS = [("return", "mean episode return"), ("length", "mean episode length (steps)"),
                  ("tracking_error_xy", "tracking error |v_xy - cmd_xy| (m/s, t >= 2 s)"),
                  ("timeout_fraction", "fraction of episodes reaching the 20 s limit")]


TOP_LEVEL_PANELS = [("randomization_scale", "randomization curriculum scale"),
                    ("action_std", "mean action std (exploration noise)")]


def compare(out, runs, from_millions=0.0):
    # With curriculum runs, the scale and the policy's noise are drawn too.
    loaded = [
        (label, [r for r in load(path) if r["env_steps"] >= from_millions * 1e6])
        for label, path in (spec.split("=", 1) for spec in runs)
    ]
    curriculum = any("randomization_scale" in r for _, rows in loaded for r in rows)
    panels = EPISODE_PANELS + (TOP_LEVEL_PANELS if curriculum else [])
    fig, axes = plt.subplots(2, 3 if curriculum else 2, figsize=(16 if curriculum else 11, 7))
    for label, rows in loaded:
        for ax, (key, _) in zip(axes.flat, panels):
            if any(key == k for k, _ in TOP_LEVEL_PANELS):
                pts = [(r["env_steps"] / 1e6, r[key]) for r in rows if key in r]
                ax.plot([x for x, _ in pts], [y for _, y in pts], lw=1, label=label)
            else:
                ax.plot(*series(rows, key), lw=1, label=label)
    for ax, (_, title) in zip(axes.flat, panels):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("env steps (millions)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    if sys.argv[1] == "--compare":
        if len(sys.argv) > 4 and sys.argv[3] == "--from":
            compare(sys.argv[2], sys.argv[5:], float(sys.argv[4]))
        else:
            compare(sys.argv[2], sys.argv[3:])
    else:
        main(sys.argv[1], sys.argv[2])
