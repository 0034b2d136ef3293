"""Command smoothness ("chatter") of one run: would a real actuator accept these commands?

Pure functions of the recorded arrays (``RunResult.command`` and ``RunResult.deflection``, one row per step,
rad), so the same numbers come out of ``mpca-sim --json``, the tables and the Rerun end-of-run event. With
Δc(k) = c(k) − c(k−1) the command's step-to-step change and Δδ(k) the surface's:

``travel_ratio``
    Σ|Δc| / Σ|Δδ|: command total variation over the surface's. A command the surface can follow has about
    the surface's travel (MOIC: 1.0-1.3); a command that zig-zags about a smooth path has several times it
    (the actuator filters the zig-zag out, but wears and heats doing so). ``overall``: both sums over all
    surfaces. A surface whose deflection travels less than ``MIN_TRAVEL_RAD`` (a locked one) has no ratio
    (null): the quotient of two near-zero numbers says nothing.
``max_jump_deg``
    max|Δc| in deg. The 60 deg/s rate limit allows 1.2 deg per 20 ms step: a larger jump is one no surface
    can follow within the step.
``reversal_share``
    the share of steps that reverse the command by more than ``REVERSAL_DEG``: Δc(k)·Δc(k−1) < 0 with
    |Δc(k)| > 0.1 deg, counted over the steps that have a Δc(k−1). A period-two oscillation reverses at every
    step. ``overall``: the worst surface's share (the target is "< 1 % on every surface").
``high_frequency_share``
    the share of the command's variation above ``HIGH_FREQUENCY_HZ``: by Parseval, the part of Σ(Δc)² that
    lies above 5 Hz in the discrete Fourier transform of Δc. 5 Hz is above every actuator's bandwidth here
    (ωn ≤ 20 rad/s = 3.2 Hz), so what lies above it barely moves the surface; a smooth command has a few per
    cent there, a period-two oscillation (25 Hz, the Nyquist frequency at T_s = 0.02 s) nearly all of it.
    ``overall``: pooled over the surfaces.

Units in the output: deg for jumps and travels, plain fractions (0..1) for shares and ratios.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

REVERSAL_DEG = 0.1          # a reversal smaller than this is solver noise, not chatter
HIGH_FREQUENCY_HZ = 5.0     # above every actuator bandwidth of the paper's cases (ωn ≤ 20 rad/s ≈ 3.2 Hz)
MIN_TRAVEL_RAD = math.radians(0.01)  # below this total deflection travel the travel ratio is undefined
DEFAULT_DT_S = 0.02         # T_s of the paper's cases


@dataclass(frozen=True)
class SurfaceChatter:
    """The four measures for one surface (see the module docstring)."""

    travel_ratio: float | None
    command_travel_deg: float
    deflection_travel_deg: float
    max_jump_deg: float
    reversal_share: float
    high_frequency_share: float | None


def _hf_energy(dc: np.ndarray, dt_s: float, cutoff_hz: float) -> tuple[float, float]:
    """(energy above cutoff, total energy) of the increments ``dc`` (n,), by Parseval on the one-sided DFT."""
    if dc.size == 0:
        return 0.0, 0.0
    spectrum = np.abs(np.fft.rfft(dc)) ** 2
    weights = np.full(spectrum.size, 2.0)      # one-sided: every bin but DC (and Nyquist) stands for two
    weights[0] = 1.0
    if dc.size % 2 == 0:
        weights[-1] = 1.0
    freq = np.fft.rfftfreq(dc.size, dt_s)
    energy = weights * spectrum
    return float(energy[freq > cutoff_hz].sum()), float(energy.sum())


def surface_chatter(command: np.ndarray, deflection: np.ndarray, dt_s: float = DEFAULT_DT_S) -> SurfaceChatter:
    """The measures for one surface from its command and deflection series (n,) in rad."""
    c, d = np.asarray(command, dtype=float), np.asarray(deflection, dtype=float)
    dc, dd = np.diff(c), np.diff(d)
    c_travel, d_travel = float(np.abs(dc).sum()), float(np.abs(dd).sum())
    reversals = (dc[1:] * dc[:-1] < 0) & (np.abs(dc[1:]) > math.radians(REVERSAL_DEG))
    hf, total = _hf_energy(dc, dt_s, HIGH_FREQUENCY_HZ)
    return SurfaceChatter(
        travel_ratio=c_travel / d_travel if d_travel >= MIN_TRAVEL_RAD else None,
        command_travel_deg=math.degrees(c_travel), deflection_travel_deg=math.degrees(d_travel),
        max_jump_deg=math.degrees(float(np.abs(dc).max())) if dc.size else 0.0,
        reversal_share=float(reversals.mean()) if reversals.size else 0.0,
        high_frequency_share=hf / total if total > 0 else None)


def chatter_metrics(command: np.ndarray, deflection: np.ndarray, surface_names: list[str],
                    dt_s: float = DEFAULT_DT_S) -> dict:
    """JSON-ready measures of a run: ``{"overall": {...}, "surfaces": {name: {...}}}`` from (n, m) arrays in rad.

    ``overall``: ``travel_ratio`` (all command travel / all deflection travel), ``max_jump_deg`` (largest on any
    surface), ``reversal_share`` (worst surface) and its ``reversal_worst_surface`` (None when no step
    reverses), ``high_frequency_share`` (pooled energy of Δc above 5 Hz). Shares are fractions, not per cent."""
    c, d = np.asarray(command, dtype=float), np.asarray(deflection, dtype=float)
    per = {name: surface_chatter(c[:, j], d[:, j], dt_s) for j, name in enumerate(surface_names)}
    c_travel = sum(s.command_travel_deg for s in per.values())
    d_travel = sum(s.deflection_travel_deg for s in per.values())
    worst = max(per, key=lambda n: per[n].reversal_share) if per else None
    share = per[worst].reversal_share if worst is not None else 0.0
    energies = [_hf_energy(np.diff(c[:, j]), dt_s, HIGH_FREQUENCY_HZ) for j in range(len(surface_names))]
    hf, total = sum(e[0] for e in energies), sum(e[1] for e in energies)
    overall = {"travel_ratio": c_travel / d_travel if d_travel >= math.degrees(MIN_TRAVEL_RAD) else None,
               "command_travel_deg": c_travel, "deflection_travel_deg": d_travel,
               "max_jump_deg": max((s.max_jump_deg for s in per.values()), default=0.0),
               "reversal_share": share, "reversal_worst_surface": worst if share > 0 else None,
               "high_frequency_share": hf / total if total > 0 else None}
    return {"overall": overall, "surfaces": {n: asdict(s) for n, s in per.items()}}


def chatter_line(overall: dict) -> str:
    """One human line of the overall measures (CLI summary, Rerun end-of-run event)."""
    ratio, hf = overall["travel_ratio"], overall["high_frequency_share"]
    return (f"command travel {'n/a' if ratio is None else f'{ratio:.2f}'}x surface travel, "
            f"max jump {overall['max_jump_deg']:.3g} deg/step, reversals > {REVERSAL_DEG:g} deg "
            f"{100 * overall['reversal_share']:.1f}% of steps"
            + (f" ({overall['reversal_worst_surface']})" if overall["reversal_worst_surface"] else "") + ", "
            f"{'n/a' if hf is None else f'{100 * hf:.0f}%'} of the variation above {HIGH_FREQUENCY_HZ:g} Hz")
