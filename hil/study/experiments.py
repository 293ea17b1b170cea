"""Chapter 5 reproduced in simulation: its four scenarios x PD and SAC x N trials
(thesis section 5.5; N = 5 as the thesis flew), each a campaign
(:mod:`hil.study.campaign`), and the chapter's three conclusions checked.

The conclusions (thesis 6.1) and how each is checked, on the steady-state figures of
each campaign (mm: the maximum of the mean, of mean + 3 sigma, and the largest 3
sigma width):

1. *SAC outperforms PD in every scenario beyond nominal, despite worse tuning of its
   gains*: SAC's nominal figure is the higher (4 mm against 1 mm in the thesis too), so
   "outperforms" is read as the thesis argues it: beyond nominal SAC's mean + 3 sigma
   grows less than PD's over its own nominal one, and wherever the fan blows SAC's
   mean + 3 sigma is the lower;
2. *the perturbation influences the tracking error more than the unknown mass, and
   both together more than either alone*: for each controller, the max of mean + 3
   sigma (what the thesis' figures show: the mean and its band) with the fan exceeds
   that with the unknown mass, and so does that with both. "Both together more than
   either alone" is checked where the thesis draws it: on PD. Its chapter 4 draws the
   same conclusion from PD alone ("the mass increase combined with perturbations has
   slightly increased tracking error for PD control above either ... alone"; "SAC
   appears to have been unaffected by the mass increase"), and chapter 5 says its
   conclusion agrees with the simulation's. So with both, PD's mean + 3 sigma exceeds
   the fan alone's, and its largest 3 sigma width exceeds either alone's (the thesis'
   figure 5.15: "the 3 sigma dispersion regions have grown larger as a result of the
   mass increase"). SAC adapts to the mass: its figures with both are the fan's to a
   few hundredths of a mm, above or below by noise, and are printed, not checked. The
   thesis saw SAC's region grow with both in its experiments, with its actuators
   saturating near the quarter point; this fan does not saturate them;
3. *SAC's dispersion between trials stays small where PD's grows large*: in both fan
   scenarios PD's largest 3 sigma width is at least twice SAC's.

Each check is printed with pass or fail and the numbers it compares.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from flightsw.config import FlightConfig

from hil.model.scenario import builtin_scenarios
from hil.study.campaign import Campaign, CampaignSpec, run_campaign, write_outputs

__all__ = ["SCENARIOS", "THESIS", "Check", "Experiments", "run_experiments", "checks",
           "format_report"]

SCENARIOS = ("nominal", "unknown-mass", "fan", "fan-unknown-mass")
# What chapter 5 says of each (its text: section 5.5), beside our figures.
THESIS = {
    ("nominal", "pd"): "about 1 mm",
    ("nominal", "sac"): "about 4 mm",
    ("unknown-mass", "pd"): "exceeds 2 mm",
    ("unknown-mass", "sac"): "about 4 mm, no more dispersion",
    ("fan", "pd"): "large 3σ region after the quarter point",
    ("fan", "sac"): "a small gap at the quarter point, then recovers",
    ("fan-unknown-mass", "pd"): "mean + 3σ up to about 240 mm",
    ("fan-unknown-mass", "sac"): "larger 3σ region than the fan alone; tracks well",
}


@dataclass
class Check:
    conclusion: int
    text: str
    passed: bool
    detail: str


@dataclass
class Experiments:
    trials: int
    seed: int
    campaigns: dict[str, Campaign]
    wall_s: float

    def figure(self, scenario: str, controller: str, what: str) -> float:
        """``what``: "mean", "upper" (mean + 3 sigma) or "width" (3 sigma), steady max."""
        st = self.campaigns[scenario].stats[controller]
        return {"mean": st.steady_max_of_mean_mm, "upper": st.steady_max_of_upper_mm,
                "width": st.steady_max_3sd_mm}[what]

    def summary(self) -> dict:
        return {"trials": self.trials, "seed": self.seed, "wall_s": round(self.wall_s, 3),
                "scenarios": {s: c.summary() for s, c in self.campaigns.items()},
                "checks": [c.__dict__ for c in checks(self)]}


def run_experiments(cfg: FlightConfig, *, trials: int = 5, seed: int = 0,
                    spec: CampaignSpec = CampaignSpec(), jobs: int | None = None,
                    out_dir: Path | None = None, formats=("png",), make_figures: bool = True,
                    progress: Callable[[str], None] | None = None) -> Experiments:
    """The four scenarios' campaigns (PD and SAC, ``trials`` each, seeds ``seed``..),
    each written to ``out_dir``/<scenario>/ when given."""
    t0 = time.perf_counter()
    shipped = builtin_scenarios()
    camps = {}
    for name in SCENARIOS:
        camps[name] = run_campaign(cfg, shipped[name], ("pd", "sac"), trials=trials,
                                   seed=seed, spec=spec, jobs=jobs, progress=progress)
        if out_dir is not None:
            write_outputs(camps[name], Path(out_dir) / name, cfg=cfg, formats=formats,
                          make_figures=make_figures)
    return Experiments(trials, seed, camps, time.perf_counter() - t0)


def checks(ex: Experiments) -> list[Check]:
    f = ex.figure
    out = []
    # 1. beyond nominal, SAC's mean + 3 sigma grows less than PD's; with the fan, lower
    parts, ok = [], True
    for s in SCENARIOS[1:]:
        dpd = f(s, "pd", "upper") - f("nominal", "pd", "upper")
        dsac = f(s, "sac", "upper") - f("nominal", "sac", "upper")
        good = dsac < dpd
        parts.append(f"{s}: +{dsac:.2f} SAC vs +{dpd:.2f} PD")
        if s.startswith("fan"):
            lower = f(s, "sac", "upper") < f(s, "pd", "upper")
            good = good and lower
            parts.append(f"{s}: {f(s, 'sac', 'upper'):.2f} SAC vs {f(s, 'pd', 'upper'):.2f} PD")
        ok = ok and good
    out.append(Check(1, "SAC outperforms PD in every scenario beyond nominal", ok,
                     "; ".join(parts)))
    # 2. fan and both > unknown mass on mean + 3 sigma, for each controller; both above
    # either alone (mean + 3 sigma and the largest 3 sigma) for PD, as the thesis draws it
    parts, ok = [], True
    names = ("unknown-mass", "fan", "fan-unknown-mass")
    for c in ("pd", "sac"):
        um, fan, both = (f(s, c, "upper") for s in names)
        wum, wfan, wboth = (f(s, c, "width") for s in names)
        good = fan > um and both > um
        if c == "pd":
            good = good and both > fan and wboth > max(wfan, wum)
        ok = ok and good
        parts.append(f"{c.upper()}: mean+3σ mass {um:.2f}, fan {fan:.2f}, both {both:.2f}; "
                     f"3σ mass {wum:.2f}, fan {wfan:.2f}, both {wboth:.2f}"
                     + (" (both against the fan: not checked, SAC adapts to the mass)"
                        if c == "sac" else ""))
    out.append(Check(2, "the perturbation matters more than the unknown mass, both more "
                        "than either", ok, "; ".join(parts)))
    # 3. PD's largest 3 sigma at least twice SAC's with the fan
    parts, ok = [], True
    for s in ("fan", "fan-unknown-mass"):
        pd, sac = f(s, "pd", "width"), f(s, "sac", "width")
        ok = ok and pd >= 2.0 * sac
        parts.append(f"{s}: PD {pd:.2f} vs SAC {sac:.2f} ({pd / sac if sac else float('inf'):.1f}x)")
    out.append(Check(3, "SAC's dispersion stays small where PD's grows large", ok,
                     "; ".join(parts)))
    return out


def format_report(ex: Experiments) -> str:
    lines = [f"chapter 5: {len(SCENARIOS)} scenarios x PD, SAC x {ex.trials} trials "
             f"(seeds {ex.seed}..{ex.seed + ex.trials - 1}), {ex.wall_s:.1f} s",
             f"{'scenario':<18}{'':<5}{'max mean':>10}{'max mean+3σ':>13}{'max 3σ':>9}   thesis",
             "-" * 92]
    for s in SCENARIOS:
        for c in ("pd", "sac"):
            lines.append(f"{s:<18}{c.upper():<5}{ex.figure(s, c, 'mean'):>10.2f}"
                         f"{ex.figure(s, c, 'upper'):>13.2f}{ex.figure(s, c, 'width'):>9.2f}"
                         f"   {THESIS[(s, c)]}")
    lines.append("")
    for ch in checks(ex):
        lines.append(f"({ch.conclusion}) {'PASS' if ch.passed else 'FAIL'}  {ch.text}")
        lines.append(f"      {ch.detail}")
    return "\n".join(lines)
