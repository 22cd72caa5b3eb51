"""The QoS profiles of the graph, named once (STYLE habit 5).

* ``STATE`` — what the graph publishes on odom, reference, attitude_target, wrench_cmd,
  rotor_cmd: reliable, so that a reliable reader (the recorder) loses nothing. A reliable
  KEEP_LAST writer drops a sample a reader has not acknowledged once ``depth`` newer ones
  are written, so the depth is the longest stall of a reader it rides out: 100 samples,
  1 s at 100 Hz (measured: a 10-minute free-running soak at a load of 7–12 with depth 10
  lost 47 of 58,910 ``reference`` samples in the bag that another reader received). A
  writer never blocks on it; the stages' own readers keep their short histories
  (``STATE_INPUT``, ``STATE_HOP``), so nothing works through a backlog.
* ``STATE_HOP`` — our subscriptions to the chain's inner hops (reference, wrench_cmd,
  rotor_cmd): reliable, depth 10.
* ``STATE_INPUT`` — our subscriptions to ``odom`` and ``attitude_target``, the two inputs
  that may come from outside the graph (odometry from MAVROS or a PX4 bridge, sensor-data
  QoS; a target from another position controller): best effort, which matches reliable
  and best-effort publishers alike (a reliable reader never matches a best-effort
  writer). Lockstep does not need these hops reliable: the simulator re-publishes the
  odometry of the step it waits for every ``retry_s`` and each stage answers a repeated
  stamp from its cache, so a sample lost on the way costs one ``retry_s`` pause and
  never a step or the result (graph = offline holds, tested). Depth 1: a stage works on
  the newest sample — in lockstep there is never more than one new, in free-running mode
  an older one is stale, and a backlog of ten would add up to ten steps to the chain's
  latency when a stage falls behind (measured on the loaded 2-core machine: the composed
  chain's median went from 2–40 ms to 1.9–7.6 ms).
* ``LATCHED`` — waypoints, planned_path, markers: reliable + transient local, so a
  late-joining guidance node (or RViz) still gets the last plan. ``ros2 topic pub``
  needs ``--qos-durability transient_local --qos-reliability reliable`` to match.
* ``TF`` — the /tf broadcast: tf2_ros's ``DynamicBroadcasterQoS`` (reliable, volatile,
  depth 100), which RViz and every tf2 listener subscribe with.
* ``CLOCK`` — /clock publisher; rclpy's time source subscribes best-effort, depth 1.
* ``SENSOR`` — the best-effort profile for a user's own odometry source (not used by
  our nodes by default).
"""
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)

def _keep_last(depth: int, reliability=ReliabilityPolicy.RELIABLE,
               durability=DurabilityPolicy.VOLATILE) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=reliability,
                      durability=durability)


STATE = _keep_last(100)
STATE_HOP = _keep_last(10)
STATE_INPUT = _keep_last(1, ReliabilityPolicy.BEST_EFFORT)
LATCHED = _keep_last(1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Subscriptions of observers that must see every message (test probes, tools): a deep
# reader history, so a slow Python callback loop does not overflow it while the graph
# runs several times faster than real time.
OBSERVER = _keep_last(1000)
CLOCK = _keep_last(1)
TF = _keep_last(100)
SENSOR = qos_profile_sensor_data


def subscription_qos(offered: list[QoSProfile], depth: int) -> QoSProfile:
    """What to subscribe with so that every offered profile matches and nothing is lost:
    reliable unless a publisher is best effort; transient local if every publisher is
    (then latched messages published before we joined arrive too)."""
    reliable = all(p.reliability != ReliabilityPolicy.BEST_EFFORT for p in offered)
    latched = bool(offered) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                    for p in offered)
    return _keep_last(depth, ReliabilityPolicy.RELIABLE if reliable
                      else ReliabilityPolicy.BEST_EFFORT,
                      DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
