"""The one place that fixes the simulation / planning time step."""

DT: float = 0.1
"""Time step [s] of every trajectory, prediction and closed-loop step (10 Hz, nuPlan / paper Sec. IV-B)."""
