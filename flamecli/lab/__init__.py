"""The research workbench on top of the solver: measuring (measure), the feedback
controller (control, an observer of the run), calibration, stress, trade-offs and
benchmarks.  The solver imports nothing from here."""
