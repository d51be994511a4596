"""Servo valve board (Wang et al. 2022): Table 4 and Fig. 4, on the emulated rig.

The shape to reproduce (PLANTS.md): BC-TD beats PI on IAPE and IMSE in tests 1
and 2, by more in test 2; the two tie on IAPE for the square wave (test 3);
BC without the tracking differentiator degrades badly under sensor noise.
"""

from __future__ import annotations

from pathlib import Path

from rig.reproduce import Case, CaseResult, figure, format_table, save

TESTS = ("test1", "test2", "test3")
CASES = [Case(f"{law} {t}", law, t) for t in TESTS for law in ("bc-td", "pi")] + [
    Case("bc-td sim+noise", "bc-td", "sim"), Case("bc sim+noise", "bc", "sim")]
PAPER = {  # Table 4 [paper]: IAPE (m), IMSE (m^2), IMSC (V^2) for BC-TD / PI
    "test1": (1.7e-3, 3.2e-3, 8.21e-7, 4.91e-6, 1.24, 22.4),
    "test2": (1.1e-3, 4.2e-3, 3.31e-7, 8.63e-6, 5.09, 10.1),
    "test3": (1.0e-2, 1.0e-2, 2.37e-6, 3.49e-6, 2.17, 5.99),
}


def checks(r: dict[str, CaseResult]) -> dict[str, bool]:
    i = {k: v.indices for k, v in r.items()}
    ratio = {t: i[f"pi {t}"]["IAPE"] / i[f"bc-td {t}"]["IAPE"] for t in TESTS}
    mse = {t: i[f"pi {t}"]["IMSE"] / i[f"bc-td {t}"]["IMSE"] for t in TESTS}
    a, b = i["bc-td test3"]["IAPE"], i["pi test3"]["IAPE"]
    return {
        "BC-TD beats PI on IAPE and IMSE in tests 1 and 2": all(ratio[t] > 1 and mse[t] > 1 for t in TESTS[:2]),
        "by more in test 2": ratio["test2"] > ratio["test1"] and mse["test2"] > mse["test1"],
        "IAPE within 30 % in test 3": abs(a - b) / max(a, b) < 0.3,
        "BC much worse than BC-TD under noise (x3 IMSE)":
            i["bc sim+noise"]["IMSE"] > 3 * i["bc-td sim+noise"]["IMSE"],
    }


def table(r: dict[str, CaseResult]) -> str:
    rows = []
    for t in TESTS:
        a, b = r[f"bc-td {t}"].indices, r[f"pi {t}"].indices
        rows.append([t, a["IAPE"], b["IAPE"], a["IMSE"], b["IMSE"], a["IMSC_SpoolCmd"], b["IMSC_SpoolCmd"],
                     b["IAPE"] / a["IAPE"], *PAPER[t][:2]])
    out = ["Table 4, emulated rig through the frames (IAPE m, IMSE m^2, IMSC V^2; after 1 s)",
           format_table(["test", "IAPE BC-TD", "IAPE PI", "IMSE BC-TD", "IMSE PI", "IMSC BC-TD",
                         "IMSC PI", "PI/BC-TD IAPE", "paper IAPE BC-TD", "paper IAPE PI"], rows)]
    a, b = r["bc-td sim+noise"].indices, r["bc sim+noise"].indices
    out += ["", "Fig. 4, simulation reference 40 + 20 sin(4 pi t) mm with LVDT noise",
            format_table(["law", "IAPE", "IMSE", "IMSC"],
                         [["BC-TD", a["IAPE"], a["IMSE"], a["IMSC_SpoolCmd"]],
                          ["BC", b["IAPE"], b["IMSE"], b["IMSC_SpoolCmd"]]]),
            f"BC / BC-TD: IAPE x{b['IAPE'] / a['IAPE']:.1f}, IMSE x{b['IMSE'] / a['IMSE']:.1f}"]
    return "\n".join(out)


def plots(r: dict[str, CaseResult], out: Path) -> list[Path]:
    fig, axes = figure(3, 2)
    for row, t in enumerate(TESTS):
        for law, style in (("bc-td", "-"), ("pi", "--")):
            res = r[f"{law} {t}"].run
            if law == "bc-td":
                axes[row][0].plot(res.t, res.monitor["r"] * 1e3, "k:", lw=1, label="reference")
            axes[row][0].plot(res.t, (res.monitor["r"] + res.monitor["e"]) * 1e3, style, lw=1,
                              label=law.upper())
            axes[row][1].plot(res.t, res.monitor["e"] * 1e3, style, lw=1, label=law.upper())
        axes[row][0].set_ylabel(f"{t}: position (mm)")
        axes[row][1].set_ylabel("error (mm)")
        axes[row][0].legend(fontsize=7)
        axes[row][1].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    paths = [save(fig, out / "hydraulic_table4.png")]
    fig, axes = figure(1, 2)
    for label in ("bc-td sim+noise", "bc sim+noise"):
        res = r[label].run
        axes[0][0].plot(res.t, res.monitor["e"] * 1e3, lw=0.8, label=label.split()[0].upper())
        axes[0][1].plot(res.t, res.commands["SpoolCmd"] * 10, lw=0.6, label=label.split()[0].upper())
    axes[0][0].set_ylabel("tracking error (mm)")
    axes[0][1].set_ylabel("valve command (V)")
    for ax in axes[0]:
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=7)
    paths.append(save(fig, out / "hydraulic_fig4.png"))
    return paths
