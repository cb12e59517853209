"""The pipeline experiment's figures: the learned segmentation against the truth, the MCMC
diagnostics of the fit and the report's summary panel (`experiments/pipeline.py`)."""

from __future__ import annotations

import numpy as np


def plot_segmentation(demos, segmentation, labels, behaviours, *, truth: bool = True):
    """Learned segmentation in behaviour colours, above the true one when `truth`."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    n = len(behaviours)
    colours = (plt.get_cmap("tab10").colors[:n] if n <= 10
               else [plt.get_cmap("hsv")(i / n) for i in range(n)])
    cmap = ListedColormap(colours)
    N = demos.y.shape[0]
    fig, axes = plt.subplots(N, 1, figsize=(10, 1.0 * N + 0.8), squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        # Transient learned states (label -1) show as blank, like dropouts.
        learned_as_behaviour = np.where(demos.mask[i], labels[segmentation[i]], -1)
        rows = (np.stack([demos.behaviour[i], learned_as_behaviour]) if truth
                else learned_as_behaviour[None]).astype(float)
        rows[rows < 0] = np.nan
        ax.imshow(rows, aspect="auto", interpolation="nearest", cmap=cmap, vmin=-0.5,
                  vmax=len(behaviours) - 0.5)
        if truth:
            ax.set_yticks([0, 1], ["truth", "learned"])
        else:
            ax.set_yticks([0], ["learned"])
        ax.set_ylabel(f"seq {i}", rotation=0, ha="right", va="center")
        if i < N - 1:
            ax.set_xticks([])
    axes[-1, 0].set_xlabel("frame (120 Hz)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in colours]
    fig.legend(handles, behaviours, ncol=len(behaviours), loc="upper center", fontsize=8)
    fig.subplots_adjust(top=0.85)
    return fig


# Label-invariant per-draw statistics: R-hat across chains is meaningful for these (feature
# labels are exchangeable, so a per-label quantity can disagree between converged chains).
DIAGNOSTIC_STATS = ("num_active_states", "num_large_states", "obs_log_lik", "hamming_to_point",
                    "num_shared_features")


def mcmc_diagnostics(fit, persistent=None):
    """Trace and rank plots of the label-invariant statistics, their R-hat / ESS, and the
    acceptance rate of each move (:attr:`inference.result.BPHMMResult.diagnostics`); with
    `persistent` (:class:`inference.diagnostics.PersistentDiagnostics`) first the rows of the
    persistent states' statistics, H_P and K_P, which the POMDP is built on."""
    import arviz as az
    import matplotlib.pyplot as plt

    diag = fit.diagnostics
    series = {n: np.asarray(fit.idata.sample_stats[n]) for n in DIAGNOSTIC_STATS}
    titles = {n: (diag["rhat"][n], diag["ess_bulk"][n]) for n in DIAGNOSTIC_STATS}
    if persistent is not None:
        summary = persistent.summary
        series = {"H_P": persistent.draws["H_P"], "K_P": persistent.draws["K_P"], **series}
        titles.update({n: (summary[n]["rhat"], summary[n]["ess_bulk"]) for n in ("H_P", "K_P")})
    names = list(series)
    stats = az.from_dict(posterior=series).posterior
    # A statistic with one value in every draw of every chain (e.g. all chains on the same
    # segmentation: hamming_to_point = 0) has no density or ranks to plot: its trace is drawn
    # by hand.
    constant = [n for n in names if np.ptp(series[n]) == 0]
    varying = [n for n in names if n not in constant]
    # One row per statistic: density and trace (arviz's trace plot), then its rank plot.
    fig, axes = plt.subplots(len(names), 3, figsize=(15, 2.6 * len(names)), squeeze=False)
    # Densities per chain, except for a float statistic that some chain holds constant (no
    # density to estimate there): its density is over all chains together.
    def chain_constant(n):
        values = series[n]
        return not np.issubdtype(values.dtype, np.integer) and np.any(np.ptp(values, 1) == 0)

    for group, combined in (([n for n in varying if not chain_constant(n)], False),
                            ([n for n in varying if chain_constant(n)], True)):
        if group:
            rows = np.array([names.index(n) for n in group])
            az.plot_trace(az.InferenceData(posterior=stats[group]), var_names=group,
                          axes=axes[rows, :2], compact=True, combined=combined)
    if varying:
        az.plot_rank(az.InferenceData(posterior=stats[varying]), var_names=varying,
                     ax=axes[[names.index(n) for n in varying], 2])
    for name in constant:
        i = names.index(name)
        value = float(series[name].flat[0])
        axes[i, 0].text(0.5, 0.5, f"{name} = {value:g} in every draw of every chain",
                        ha="center", va="center", transform=axes[i, 0].transAxes)
        axes[i, 0].set_axis_off()
        axes[i, 1].plot(series[name].T)
        axes[i, 1].set_xlabel("draw")
        axes[i, 2].set_axis_off()
    for ax, name in zip(axes[:, 0], names):
        if name in varying:
            rhat, ess = titles[name]
            ax.set_title(f"{name}  (R-hat {float(rhat):.3f}, ESS {float(ess):.0f})", fontsize=9)
    fig.tight_layout()
    return fig, diag


def plot_report(report):
    import matplotlib.pyplot as plt

    cert, naive = report["certificate"], report["naive_certificate"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    ax = axes[0]
    names = ["V^f on true M", f"certificate\n(confidence {cert['confidence']:.2f})",
             "naive (decoded\nstates as true)", "V^g on true M\n[bounds]"]
    ax.errorbar([0], [report["V_f_true"]], fmt="o", color="C0")
    ax.vlines(1, cert["value_lower"], cert["value_upper"], color="C1", lw=6)
    ax.vlines(2, naive["value_lower"], naive["value_upper"], color="C7", lw=6)
    ax.vlines(3, report["V_g_true_lower"], report["V_g_true_upper"], color="C2", lw=6)
    ax.plot([3], [report["V_g_true_lower"]], "o", color="C2")
    ax.axhline(report["V_f_true"], color="C0", lw=0.5, ls=":")
    ax.set_xticks(range(4), names, fontsize=8)
    ax.set_ylabel(f"{report['horizon']}-step expected reward")
    ax.set_title("Planned policy on the true model")
    ax = axes[1]
    eps = [report["loss_upper"], cert["loss_bound"], naive["loss_bound"],
           report["certified_epsilon"].get("l1_model", np.nan),
           report["certified_epsilon"].get("hoeffding_model", np.nan),
           report["certified_epsilon_paper_theorem2"]]
    labels = ["measured loss\n(upper)", "certificate", "naive", "simulation\nlemma (L1)",
              "Theorem 2\n(Hoeffding,\njoint)", "Theorem 2\n(paper bound,\nper entry)"]
    eps = np.asarray(eps, float)
    finite = np.isfinite(eps)
    top = 10 * np.max(eps[finite], initial=1.0)
    heights = np.where(finite, np.maximum(eps, 1e-6), top)
    ax.bar(range(len(eps)), heights, color=["C0", "C1", "C7", "C3", "C4", "C5"],
           hatch=[None if f else "//" for f in finite])
    for i in np.flatnonzero(~finite):
        ax.text(i, top, "inf", ha="center", va="bottom", fontsize=7)
    ax.set_yscale("log")
    ax.set_ylim(top=top * 3)
    ax.set_xticks(range(len(eps)), labels, fontsize=7)
    ax.set_title(f"Loss and certified bounds (certificate at {cert['confidence']:.2f}; "
                 f"the rest at delta = {report['delta']})\n"
                 f"(hatched: infinite, {report['unvisited_pairs']} pairs never visited)",
                 fontsize=8)
    ax = axes[2]
    E_l = np.asarray(report["observation"]["E_learned"])
    im = ax.imshow(E_l, vmin=0, vmax=1, cmap="viridis")
    for (i, j), v in np.ndenumerate(E_l):
        ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=6,
                color="k" if v > 0.5 else "w")
    ax.set_title("E learned (rows: behaviours)")
    ax.set_xlabel("decoded behaviour")
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle(f"Pipeline: {report['learned_num_states']} persistent states learned "
                 f"(truth {report['true_num_states']}), Hamming {report['hamming']:.3f}")
    fig.tight_layout()
    return fig
