"""Open-loop diagnostics of trained policies and frozen backbones (why a policy fails).

Leaves run as modules from the repository root (``python3 -m experiments.diagnostics.NAME``);
nothing imports them.
"""
