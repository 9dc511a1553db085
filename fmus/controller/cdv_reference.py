"""The paper's reference trajectories x1d(t) (Sec. IV.B, IV.C): the one definition, used by the
controllers (trajectory_case 1, 2) and by the master's true tracking error. A module of its
own, standard library only, so that the master measures against it without importing the
controller. Its file name is unique across the project's FMUs (PythonFMU #228)."""
from __future__ import annotations


def reference(t: float, case: int) -> tuple[float, float, float]:
    """x1d, x1d', x1d'' (m, m/s, m/s^2) of Case 1 (Sec. IV.B) or Case 2 (Sec. IV.C); t <= 5
    belongs to the first piece of Case 2, t > 15 to the last."""
    if case == 1:
        return (1.0 + t, 1.0, 0.0)
    if case == 2:
        if t <= 5.0:
            return (1.0 + 0.1 * t * t, 0.2 * t, 0.2)
        if t <= 15.0:
            return (t - 1.5, 1.0, 0.0)
        return (-0.1 * t * t + 4.0 * t - 24.0, -0.2 * t + 4.0, -0.2)
    raise ValueError(f"trajectory_case = {case} has no built-in reference (1 or 2)")
