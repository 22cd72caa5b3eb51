"""Fixtures and demo plants around the protocol layers (not runtime protocol code).

Modules
-------
vehicle_endpoint  VehicleEndpoint: a PX4-like MAVLink test vehicle around the core plant
                  (core/plant: rotor model, motor dynamics, LGVI) — a fixture, not PX4;
                  ``qgc-vehicle`` / ``python -m quad_geometric_control.sim.vehicle_endpoint``.
testing           in-memory MAVLink transports and a free-port helper for tests.

Submodules are imported explicitly; importing this package imports nothing else.
"""
