"""The one vehicle model: rotor model, motor dynamics, disturbances, LGVI (eq. 45)."""
