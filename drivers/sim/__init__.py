"""Simulated CiA 402 servo drives: a real CANopen slave per node, many on one python-can bus.

`SimNetwork(bus, drive_params_from_mm(range(1, 17), ...))` boots them; see network.py.
"""
from drivers.events import SteppedClock
from drivers.sim.dynamics import DynamicsSpec, apply_dynamics
from drivers.sim.faults import FaultSpec, apply_fault, clear_fault
from drivers.sim.lss_slave import LssSlave, at_one_node_id
from drivers.sim.motion import Axis, AxisLimits
from drivers.sim.network import BusIO, SimNetwork, SocketcanIO, make_io
from drivers.sim.slave import SimDrive, SimDriveParams, drive_params_from_mm

__all__ = ["Axis", "AxisLimits", "BusIO", "DynamicsSpec", "FaultSpec", "LssSlave", "SimDrive", "SimDriveParams",
           "SimNetwork", "SocketcanIO", "SteppedClock", "apply_dynamics", "apply_fault", "at_one_node_id",
           "clear_fault", "drive_params_from_mm", "make_io"]
