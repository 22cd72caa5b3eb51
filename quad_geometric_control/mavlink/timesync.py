"""TIMESYNC clock-offset estimation (pure; clocks are passed in as integers, ns).

Protocol, as PX4 implements it (``src/modules/mavlink/mavlink_timesync.cpp``): a request
carries ``tc1 = 0, ts1 = t_sender``; the responder answers ``tc1 = t_responder,
ts1 = (echoed)``. When the answer to one of our requests arrives at local time ``now``,
assuming a symmetric path,

    offset = (ts1 + now) / 2 − tc1        (local clock − remote clock, ns)
    rtt    = now − ts1

PX4 rejects samples with an RTT above 10 ms and filters the rest; this estimator does the
same with an exponential filter, a hard reset after repeated large jumps (a reboot of
the other side), and a convergence flag after a few accepted samples.
"""
from __future__ import annotations

from collections import deque

__all__ = ['TimesyncEstimator', 'VehicleClock']


class TimesyncEstimator:
    """Estimate ``offset_ns = local − remote`` from TIMESYNC exchanges.

    Parameters
    ----------
    max_rtt_ns : samples with a longer round trip are discarded (PX4: 10 ms).
    alpha : exponential filter weight of a new sample, (0, 1].
    jump_ns : a sample further than this from the estimate counts as a jump; after
        ``max_jumps`` consecutive jumps the estimate is reset to the new sample.
    converge_samples : accepted samples before :attr:`converged` becomes True.
    """

    def __init__(self, max_rtt_ns: int = 10_000_000, alpha: float = 0.2,
                 jump_ns: int = 10_000_000, max_jumps: int = 3, converge_samples: int = 3,
                 outstanding: int = 32):
        if not (0.0 < alpha <= 1.0):
            raise ValueError(f'alpha must lie in (0, 1], got {alpha}')
        self.max_rtt_ns = int(max_rtt_ns)
        self.alpha = float(alpha)
        self.jump_ns = int(jump_ns)
        self.max_jumps = int(max_jumps)
        self.converge_samples = int(converge_samples)
        self._pending: deque[int] = deque(maxlen=int(outstanding))
        self.offset_ns: float | None = None
        self.rtt_ns: int | None = None
        self.samples = 0
        self.rejected = 0
        self._jumps = 0

    @property
    def converged(self) -> bool:
        return self.offset_ns is not None and self.samples >= self.converge_samples

    def reset(self) -> None:
        self._pending.clear()
        self.offset_ns = None
        self.rtt_ns = None
        self.samples = 0
        self._jumps = 0

    def make_request(self, now_ns: int) -> tuple[int, int]:
        """(tc1, ts1) of a request sent at local time ``now_ns``; remembered for matching."""
        now_ns = int(now_ns)
        self._pending.append(now_ns)
        return 0, now_ns

    def handle(self, tc1: int, ts1: int, now_ns: int) -> tuple[int, int] | None:
        """Process a received TIMESYNC. Returns the (tc1, ts1) reply to send for a request,
        or None (an answer to us is absorbed into the estimate; anything else is ignored)."""
        tc1, ts1, now_ns = int(tc1), int(ts1), int(now_ns)
        if tc1 == 0:
            return now_ns, ts1
        if ts1 not in self._pending:
            return None                      # an answer to somebody else's request
        self._pending.remove(ts1)
        rtt = now_ns - ts1
        if rtt < 0 or rtt > self.max_rtt_ns:
            self.rejected += 1
            return None
        sample = 0.5 * (ts1 + now_ns) - tc1
        self.rtt_ns = rtt
        if self.offset_ns is None:
            self.offset_ns = sample
        elif abs(sample - self.offset_ns) > self.jump_ns:
            self._jumps += 1
            if self._jumps < self.max_jumps:
                self.rejected += 1
                return None
            self.offset_ns = sample            # the other side restarted its clock
            self.samples = 0
        else:
            self.offset_ns += self.alpha * (sample - self.offset_ns)
        self._jumps = 0
        self.samples += 1
        return None

    def remote_to_local_s(self, t_remote_s: float) -> float | None:
        """Remote time (s) on the local clock, or None before any accepted sample."""
        if self.offset_ns is None:
            return None
        return float(t_remote_s) + self.offset_ns * 1e-9


class VehicleClock:
    """Stamps on the vehicle's own clock, placed near the local epoch.

    A telemetry sample carries the vehicle's time (PX4: ``time_usec`` since boot; in SITL
    the *simulated* time, which runs slower than the wall clock when the machine is loaded
    and at ``PX4_SIM_SPEED_FACTOR``). Stamping odometry with it, ``stamp = t_vehicle +
    offset`` with the offset fixed at the first sample (local epoch − t_vehicle), keeps
    every plan sampled at an odometry stamp (guidance) on the clock the vehicle's physics
    runs on: a plan then asks the vehicle for the accelerations it was designed with,
    whatever the simulation's speed. On a real vehicle the two clocks agree to ppm.

    A vehicle time that goes back by more than ``reboot_s`` (a reboot) or jumps ahead by
    more than ``jump_s`` re-anchors the offset (``anchors`` counts them); a small
    backwards step (reordered datagrams) is stamped as is and reported by :meth:`stamp`'s
    caller seeing a non-increasing stamp.
    """

    def __init__(self, reboot_s: float = 1.0, jump_s: float = 10.0):
        self.reboot_s = float(reboot_s)
        self.jump_s = float(jump_s)
        self.offset_s: float | None = None
        self.anchors = 0
        self._last_vehicle: float | None = None

    def stamp(self, t_vehicle_s: float, local_epoch_s: float) -> float:
        """The stamp (s, local epoch) of a sample taken at vehicle time ``t_vehicle_s``,
        received at local epoch time ``local_epoch_s``."""
        t = float(t_vehicle_s)
        last = self._last_vehicle
        if self.offset_s is None or (last is not None and (t < last - self.reboot_s
                                                           or t > last + self.jump_s)):
            self.offset_s = float(local_epoch_s) - t
            self.anchors += 1
        self._last_vehicle = t if last is None else max(t, last)
        return t + self.offset_s

    def vehicle_now(self, t_vehicle_latest_s: float, seconds_since_latest: float) -> float:
        """The stamp that "now" has on this clock: the newest sample's stamp plus the
        time since it arrived (s)."""
        if self.offset_s is None:
            raise RuntimeError('VehicleClock.vehicle_now() before the first stamp()')
        return float(t_vehicle_latest_s) + self.offset_s + float(seconds_since_latest)
