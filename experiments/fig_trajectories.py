"""The paper's trajectory figure and its Fig. 2 stand-in (the testbed scene).

`trajectories`: 3-D positions of the three markers over frames 11000-14000 of one generated
experiment (the paper's window; tiny scale uses a 1400-frame sequence and frames 1100-1400),
one panel per marker with its x / y / z traces, the background coloured by the true behaviour.
`testbed`: a schematic of the scene: five lanes with the ego car and an optional front vehicle,
and the driver seen from behind the wheel with the three markers in each behaviour's pose.

    python -m experiments.fig_trajectories --scale tiny
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import models.driving as dr
from experiments.common import FIGURES, check_scale, parse_args, save_outputs, use_agg_backend

OUTPUTS = ("trajectories", "testbed")

# (num_sequences, num_frames, window start, window end)
_SIZES = {"tiny": (1, 1400, 1100, 1400), "default": (4, 14000, 11000, 14000),
          "paper": (4, 14000, 11000, 14000)}
_COLOURS = ("#d9d9d9", "#8dd3c7", "#80b1d3", "#fb8072", "#fdb462", "#bebada")


def _segments(labels: np.ndarray):
    """(start, stop, label) runs of a label sequence."""
    change = np.flatnonzero(np.diff(labels)) + 1
    starts = np.r_[0, change]
    stops = np.r_[change, len(labels)]
    return [(int(a), int(b), int(labels[a])) for a, b in zip(starts, stops)]


def _plot_trajectories(y, labels, start, stop):
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    frames = np.arange(start, stop)
    fig, axes = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True)
    for m, (ax, marker) in enumerate(zip(axes, dr.MARKERS)):
        for a, b, d in _segments(labels):
            ax.axvspan(start + a - 0.5, start + b - 0.5, color=_COLOURS[d], lw=0, alpha=0.8)
        for c, (coord, style) in enumerate(zip("xyz", ("-", "--", ":"))):
            ax.plot(frames, y[:, 3 * m + c], style, color="k", lw=0.8, label=coord)
        ax.set_ylabel(f"{marker.replace('_', ' ')} (m)")
        ax.legend(loc="upper right", ncol=3, fontsize=8, framealpha=0.9)
    axes[-1].set_xlabel("frame (120 Hz)")
    handles = [Patch(color=_COLOURS[d], label=name) for d, name in enumerate(dr.BEHAVIOURS)]
    fig.suptitle(f"Marker trajectories, frames {start}-{stop}; background = true behaviour "
                 "(gaps = dropouts)")
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.955), ncol=6,
               fontsize=9, frameon=False)
    return fig


def _plot_testbed(config: dr.TestbedConfig):
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, FancyArrowPatch, Rectangle

    fig, (road, cab) = plt.subplots(1, 2, figsize=(11, 5.5),
                                    gridspec_kw={"width_ratios": (1, 1.4)})
    # Road seen from above: lanes 0 (left) .. num_lanes - 1, driving upwards.
    nl, width = config.num_lanes, 1.0
    road.add_patch(Rectangle((0, 0), nl * width, 10, color="#555555"))
    for k in range(1, nl):
        road.plot([k * width] * 2, [0, 10], "--", color="w", lw=1)
    lane = config.middle_lane
    ego = Rectangle((lane * width + 0.25, 2), 0.5, 1.0, color="#1f77b4")
    front = Rectangle((lane * width + 0.25, 6), 0.5, 1.0, color="#d62728", alpha=0.6, ls="--",
                      fill=True)
    road.add_patch(ego)
    road.add_patch(front)
    road.text(lane * width + 0.5, 1.6, "ego", ha="center", va="top", color="w", fontsize=9)
    road.text(lane * width + 0.5, 7.2, "front vehicle\n(present / absent)", ha="center",
              va="bottom", color="w", fontsize=8)
    for dx, name in ((-1, "turn_left: lane - 1"), (1, "turn_right: lane + 1")):
        road.add_patch(FancyArrowPatch((lane * width + 0.5, 3.2),
                                       ((lane + dx) * width + 0.5, 4.8),
                                       arrowstyle="->", color="w", mutation_scale=12,
                                       connectionstyle=f"arc3,rad={0.2 * dx}"))
        road.text((lane + 1.4 * dx) * width + 0.5, 5.0, name, ha="center", color="w", fontsize=7)
    for k in range(nl):
        road.text(k * width + 0.5, 0.3, f"lane {k}", ha="center", color="w", fontsize=8)
    road.set_xlim(0, nl * width)
    road.set_ylim(0, 10)
    road.set_aspect("equal")
    road.axis("off")
    road.set_title(f"Road: {nl} lanes (S_R), front vehicle (S_E)")

    # The cab seen from behind the driver: horizontal = lateral (+ = right, i.e. -y), vertical = z.
    pose = dr.steady_pose(config).reshape(len(dr.BEHAVIOURS), 3, 3)
    hub = np.asarray(config.hub)
    cab.add_patch(Circle((-hub[1], hub[2]), config.rim_radius, fill=False, lw=6, color="#444"))
    cab.add_patch(Circle((0.0, 1.0), 0.09, fill=False, lw=1.5, color="#777"))  # driver's head
    cab.text(0.0, 1.0, "head", ha="center", va="center", fontsize=7, color="#777")
    marker_style = {"left_hand": ("o", "#2ca02c"), "right_hand": ("s", "#d62728"),
                    "wheel": ("^", "#1f77b4")}
    for m, marker in enumerate(dr.MARKERS):
        sym, colour = marker_style[marker]
        cab.scatter(-pose[0, m, 1], pose[0, m, 2], marker=sym, s=90, color=colour, zorder=3,
                    label=f"{marker.replace('_', ' ')} marker")
    for d in (dr.TURN_LEFT, dr.TURN_RIGHT):
        cab.scatter(-pose[d, :, 1], pose[d, :, 2], marker="x", s=40, color="#555", zorder=3)
        cab.annotate(dr.BEHAVIOURS[d], (-pose[d, 2, 1], pose[d, 2, 2]), fontsize=7,
                     xytext=(0, 6), textcoords="offset points", ha="center")
    grip = pose[0, 1]
    for d in dr.DISTRACTIONS:
        target = pose[d, 1]
        cab.add_patch(FancyArrowPatch((-grip[1], grip[2]), (-target[1], target[2]),
                                      arrowstyle="->", ls=":", color="#d62728",
                                      mutation_scale=12))
        cab.scatter(-target[1], target[2], marker="s", s=50, facecolor="none",
                    edgecolor="#d62728", zorder=3)
        cab.annotate(dr.BEHAVIOURS[d], (-target[1], target[2]), fontsize=8,
                     xytext=(6, 4), textcoords="offset points")
    cab.set_xlim(-0.35, 0.55)
    cab.set_ylim(0.35, 1.25)
    cab.set_aspect("equal")
    cab.set_xlabel("lateral position, + = right (m)")
    cab.set_ylabel("height z (m)")
    cab.legend(loc="lower left", fontsize=8)
    cab.set_title("Driver (S_D): three OptiTrack-style markers, 6 behaviours")
    fig.suptitle("Driver-assistance testbed (stand-in for the paper's OpenDS set-up, Fig. 2)")
    fig.tight_layout()
    return fig


def run(*, scale: str = "default", seed: int = 0, out_dir: Path = FIGURES) -> dict:
    check_scale(scale)
    use_agg_backend()
    config = dr.TestbedConfig()
    num_sequences, num_frames, start, stop = _SIZES[scale]

    tic = time.perf_counter()
    demo = dr.demonstrations(seed, config, num_sequences=num_sequences, num_frames=num_frames)
    generation_s = time.perf_counter() - tic

    y, labels = demo.y[0, start:stop].astype(np.float64), demo.behaviour[0, start:stop]
    segments = _segments(demo.behaviour.ravel())  # across sequence joins: close enough
    counts = np.bincount(labels, minlength=len(dr.BEHAVIOURS))
    all_counts = np.bincount(demo.behaviour.ravel(), minlength=len(dr.BEHAVIOURS))
    observed = demo.mask[0, start:stop]
    window_means = {name: np.nanmean(y[observed & (labels == d)], axis=0).round(4).tolist()
                    for d, name in enumerate(dr.BEHAVIOURS) if (observed & (labels == d)).any()}
    traj = {
        "scale": scale, "seed": seed,
        "num_sequences": num_sequences, "num_frames": num_frames,
        "experiment": 0, "frame_range": [start, stop],
        "frame_rate_hz": config.frame_rate, "epoch_frames": config.epoch_frames,
        "columns": list(dr.COORDS),
        "window_behaviour_frames": dict(zip(dr.BEHAVIOURS, counts.tolist())),
        "window_segments": len(_segments(labels)),
        "window_dropout_fraction": float(1.0 - observed.mean()),
        "window_mean_position_m": window_means,
        "all_behaviour_fraction": dict(zip(dr.BEHAVIOURS, (all_counts / all_counts.sum())
                                           .round(4).tolist())),
        "mean_segment_s": float(demo.behaviour.size / len(segments) / config.frame_rate),
        "dropout_fraction": float(1.0 - demo.mask.mean()),
        "marker_dropout_fraction": dict(zip(dr.MARKERS, demo.missing.mean(axis=(0, 1))
                                            .round(5).tolist())),
        "lanes_visited": sorted(np.unique(demo.lane).tolist()),
        "front_fraction": float(demo.front.mean()),
        "generation_seconds": round(generation_s, 3),
    }
    save_outputs(out_dir, "trajectories", traj, _plot_trajectories(y, labels, start, stop))

    model = dr.decision_model(config)
    scene = {
        "num_lanes": config.num_lanes, "behaviours": list(dr.BEHAVIOURS),
        "actions": list(dr.ACTIONS), "markers": list(dr.MARKERS),
        "num_states": config.num_states,
        "state_index": "(behaviour * num_lanes + lane) * 2 + front",
        "steady_pose_m": {name: p.round(4).tolist()
                          for name, p in zip(dr.BEHAVIOURS, dr.steady_pose(config))},
        "reward_table": {"rows": list(dr.REWARD_CATEGORIES), "columns": list(dr.ACTIONS),
                         "values": [list(r) for r in config.reward_table]},
        "r_max": float(np.abs(model.R).max()),
        "b0_support": {model.state_names[s]: float(model.b0[s])
                       for s in np.flatnonzero(model.b0)},
        "epoch_s": config.epoch_s, "mean_dwell_s": dict(zip(dr.BEHAVIOURS, config.mean_dwell_s)),
    }
    save_outputs(out_dir, "testbed", scene, _plot_testbed(config))
    return {"trajectories": traj, "testbed": scene}


def main(argv=None):
    args = parse_args(__doc__.splitlines()[0], argv)
    out = run(scale=args.scale, seed=args.seed, out_dir=args.out_dir)
    t = out["trajectories"]
    print(f"trajectories: frames {t['frame_range']} of experiment 0, "
          f"{t['window_segments']} segments, generated in {t['generation_seconds']} s")


if __name__ == "__main__":
    main()
