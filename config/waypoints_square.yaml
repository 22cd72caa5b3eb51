# A waypoint course for `qgc-waypoints --file` (map frame, ENU, metres).
points_enu:
  - [1.0, 0.0, 1.5]
  - [1.0, 1.0, 2.0]
  - [0.0, 1.0, 1.5]
  - [0.0, 0.0, 1.0]
