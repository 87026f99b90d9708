"""SimulationService: wraps reactive_dmp.control.ControlLoop (placeholder until it lands)."""

from __future__ import annotations

from reactive_dmp.control import ControlLoop  # noqa: F401  (ImportError -> simulation disabled)
