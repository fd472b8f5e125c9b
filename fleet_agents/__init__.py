"""The vehicle: kinematics, D-MPC controller, formation shapes, simulated gliders.

The modules here are pure computation on numpy arrays (no Zenoh, asyncio or msgpack;
a test enforces it). The agent process that feeds them is a thin shell on top.
"""

# first, before anything imports numpy: one BLAS kernel on every machine
from fleet_agents import reproducible  # noqa: F401

# isort: split

from fleet_agents.control.kinematics import (
    formation_step,
    relative_displacement,
    rotation,
    vehicle_step,
    wrap_angle,
)
from fleet_agents.control.mpc import DmpcController, SolveStatus, StepResult
from fleet_agents.control.params import InputLimits, MpcSettings, MpcWeights
from fleet_agents.control.prediction import HorizonModel, leader_inputs, predict_displacements
from fleet_agents.errors import ArgumentError, ConfigError, FleetError
from fleet_agents.formation.shapes import Shape, place_formation, wedge
from fleet_agents.simulation import FormationRun, SimulatedGlider, simulate_formation

__all__ = [
    "ArgumentError",
    "ConfigError",
    "DmpcController",
    "FleetError",
    "FormationRun",
    "HorizonModel",
    "InputLimits",
    "MpcSettings",
    "MpcWeights",
    "Shape",
    "SimulatedGlider",
    "SolveStatus",
    "StepResult",
    "formation_step",
    "leader_inputs",
    "place_formation",
    "predict_displacements",
    "relative_displacement",
    "rotation",
    "simulate_formation",
    "vehicle_step",
    "wedge",
    "wrap_angle",
]
