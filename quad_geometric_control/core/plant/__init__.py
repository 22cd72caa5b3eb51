"""The one vehicle model, used by every plant of the project (DESIGN §5).

Modules
-------
vehicle        ``Plant`` (one vehicle) and its batched twin ``BatchPlant`` (the fleet):
               actuators → wrench → disturbances → LGVI → measurement, one step contract.
rotors         ``RotorModel``: speed band, exact first-order motor lag (optional rate
               limit), rotor speeds → wrench through eq. (44)'s matrix (from the mixer).
lgvi           ``LGVI``: eq. (45), implicit Newton or the paper's explicit F_k; the scalar
               step and the fleet's structure-of-arrays kernel side by side.
disturbances   wind, gusts, disturbance torque, model error, odometry noise and delay.

Users: core/closed_loop.py (offline), core/fleet.py (fleet), core/sim_loop.py (the
simulator node's), sim/vehicle_endpoint.py (the PX4-like test vehicle).
"""
from .vehicle import ACTUATORS, BatchPlant, Plant

__all__ = ['ACTUATORS', 'BatchPlant', 'Plant']
