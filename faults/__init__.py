"""runwaynav faults layer: fault models over measurement streams, fault-scenario files
(an approach + faults + filter and integrity settings), experiment campaigns, their metrics and
plots. The integrity monitor itself sits beside the filter (``fusion.integrity``); see
docs/faults.md and docs/integrity.md.
"""
from faults.context import context_for_log, context_for_simulation
from faults.models import FAULT_TYPES, SENSORS, Fault, FaultContext, Window, apply_faults
from faults.scenario import FaultScenario, faults_from_tables, load_fault_scenario, load_faults

__all__ = [
    "FAULT_TYPES", "SENSORS", "Fault", "FaultContext", "Window", "apply_faults",
    "context_for_log", "context_for_simulation", "faults_from_tables", "load_faults",
    "FaultScenario", "load_fault_scenario",
]
