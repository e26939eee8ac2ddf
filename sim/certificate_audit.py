"""Audit of the certificates against the motion the plant really executed.

A ``moving`` (or ``recovering``) answer given at time t promises that everything the arm
occupies from its q reading until ``valid_until`` lies inside the answer's ``boxes``; and
when stop answers follow it (q̇ = 0, no boxes), that the brake the arm then performs stays
inside the same boxes until the next answer with boxes is given. The audit holds every
such answer to that promise on the plant's executed 1 kHz samples (ground truth the
controller never sees), so a tracking tolerance, latency or brake model that is too
optimistic shows up as a violation of kind ``certificate`` in the campaign.

Window of a certified answer i given at t_i (``q_latency`` is the plant's joint-reading
latency, so the q it certified from was the arm's at t_i − q_latency)::

    start_i = t_i − q_latency
    end_i   = valid_until_i                       if answer i + 1 has boxes
            = t_j (next answer with boxes)        if answers i + 1 … j − 1 are stops
            = the last executed sample            if none follows

A sample at τ ∈ [start_i, end_i] breaches answer i if no box of it contains the sample
(closed boxes, per joint lo ≤ q ≤ hi).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from planner.transforms import Array

EPS_T = 1e-9  # s: sample times are sums of 1 ms steps
CERTIFICATE = "certificate"  # the violation kind the audit adds to the plant's


@dataclass(frozen=True)
class AuditResult:
    """``certified``: answers that carried boxes; ``breached``: those with an executed sample
    outside every box of theirs; ``samples_outside``: such samples over all answers;
    ``worst_excursion_rad``: the largest distance (max-norm, rad) of such a sample to the
    nearest of its answer's boxes (0 when nothing left a box)."""

    certified: int
    breached: int
    samples_outside: int
    worst_excursion_rad: float


class CertificateAudit:
    """Collect the answers and the executed samples of one run, then ``result()``."""

    def __init__(self, q_latency_s: float, t0: float, q0: ArrayLike) -> None:
        self.q_latency = float(q_latency_s)
        self._answers: list[tuple[float, Array | None, Array | None, float]] = []
        self._times: list[Array] = [np.array([float(t0)])]
        self._samples: list[Array] = [np.asarray(q0, dtype=float)[None].copy()]

    def answer(self, t: float, boxes: tuple[ArrayLike, ArrayLike] | None, valid_until: float | None) -> None:
        """One controller answer at time t: its (lo, hi) boxes (k, dof) or None (a stop)."""
        if boxes is None:
            self._answers.append((float(t), None, None, float("nan")))
            return
        lo, hi = (np.atleast_2d(np.asarray(b, dtype=float)) for b in boxes)
        self._answers.append((float(t), lo, hi, float(valid_until) if valid_until is not None else float(t)))

    def executed(self, times: ArrayLike, Q: ArrayLike) -> None:
        """The samples (times (m,), Q (m, dof), increasing times) the plant executed after the last answer."""
        self._times.append(np.asarray(times, dtype=float).ravel())
        self._samples.append(np.asarray(Q, dtype=float))

    def result(self) -> AuditResult:
        T = np.concatenate(self._times)  # in time order: t0, then each step's samples
        Q = np.vstack(self._samples)
        certified = breached = outside = 0
        worst = 0.0
        n = len(self._answers)
        for i, (t, lo, hi, valid_until) in enumerate(self._answers):
            if lo is None or hi is None:
                continue
            certified += 1
            end = valid_until
            j = i + 1
            while j < n and self._answers[j][1] is None:
                j += 1
            if j > i + 1:  # stops followed: the arm brakes in these boxes until the next answer with boxes
                end = self._answers[j][0] if j < n else float(T[-1])
            a = int(np.searchsorted(T, t - self.q_latency - EPS_T, side="left"))
            b = int(np.searchsorted(T, end + EPS_T, side="right"))
            P = Q[a:b]
            if not len(P):
                continue
            inside = np.all((P[:, None, :] >= lo[None]) & (P[:, None, :] <= hi[None]), axis=2).any(axis=1)
            if inside.all():
                continue
            out = P[~inside]
            breached += 1
            outside += len(out)
            gap = np.maximum(lo[None] - out[:, None, :], out[:, None, :] - hi[None]).max(axis=2).min(axis=1)
            worst = max(worst, float(gap.max()))
        return AuditResult(certified, breached, outside, worst)
