"""Seat acceleration of each run's best design (the paper's Fig. 5), all runs on one plot.

Each design is integrated again (the model's reference RK4, with the run's dt and t_end) on
the road profile that gives its larger peak. Writes response.png and response.csv (run,
variant, profile, wavelength, peak from the run log, peak of the recomputed history).
"""

import sys

import numpy as np
from common import load_runs, out_dir, parser, pyplot, save_figure, skip, write_csv

from distga.model import reference_response
from distga.model.params import LAMBDAS
from distga.problems import SuspensionProblem
from distga.problems.suspension import steps_of


def main() -> None:
    args = parser(__doc__).parse_args()
    plt = pyplot()
    out = out_dir(args.out)
    fig, ax = plt.subplots(figsize=(7, 4))
    rows = []
    for run in load_runs(args.runs):
        prob = run.job.values["problem"]
        if prob["kind"] != "suspension":
            skip(run, f"a {run.variant} problem, not the suspension: no response to draw")
            continue
        x = SuspensionProblem(run.variant).full_designs(np.asarray(run.best["design"])[None])[0]
        peaks = run.profile_peaks
        k = int(np.argmax(peaks))
        n_steps = steps_of(prob["t_end"], prob["dt"])
        t, _, acc, _ = reference_response(x, LAMBDAS[k], prob["dt"], n_steps)
        peak = peaks[k]
        ax.plot(
            t, acc, lw=1, label=f"{run.label} ({run.variant}, profile {k + 1}, peak {peak:.4g})"
        )
        rows.append([run.label, run.variant, k + 1, LAMBDAS[k], peak, float(np.abs(acc).max())])
    if not rows:
        sys.exit("error: none of the runs is of the suspension problem")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("seat acceleration $\\ddot q_1$ [m/s$^2$]")
    ax.set_title("Response of the best designs (cf. paper Fig. 5)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, out / "response.png")
    header = ["run", "variant", "profile", "wavelength_m", "peak", "peak_recomputed"]
    write_csv(out / "response.csv", header, rows)


if __name__ == "__main__":
    main()
