"""TIMESYNC offset estimator (pure; every time is passed in, nothing reads a clock).

MAVLink TIMESYNC: a request carries ``tc1 = 0, ts1 = t_local_ns``; the answer carries
``tc1 = t_remote_ns`` (the responder's clock when it answered) and our ``ts1`` echoed. With the
answer received at local time ``t_rx_ns``:

    rtt_ns    = t_rx_ns − ts1
    offset_ns = tc1 − (ts1 + t_rx_ns) / 2          (remote ≈ local + offset)

Samples with ``rtt > max_rtt_ns`` are refused. The estimate is the first sample, then an
exponential average with weight ``alpha``. If ``reset_after`` consecutive samples disagree
with the estimate by more than ``reset_threshold_ns`` (autopilot reboot, or a lockstep
simulation whose clock does not run at wall speed), the estimator restarts from the latest one.

Requests from the autopilot (``tc1 == 0``) are answered with ``(t_local_ns, ts1)``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TimesyncSample:
    offset_ns: float
    rtt_ns: int


class TimesyncEstimator:
    def __init__(
        self,
        alpha: float = 0.1,
        max_rtt_ns: int = 50_000_000,
        reset_threshold_ns: int = 100_000_000,
        reset_after: int = 3,
    ) -> None:
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
        if max_rtt_ns <= 0 or reset_threshold_ns <= 0 or reset_after < 1:
            raise ValueError(
                f"max_rtt_ns, reset_threshold_ns must be > 0 and reset_after ≥ 1, got "
                f"{max_rtt_ns!r}, {reset_threshold_ns!r}, {reset_after!r}"
            )
        self.alpha = alpha
        self.max_rtt_ns = max_rtt_ns
        self.reset_threshold_ns = reset_threshold_ns
        self.reset_after = reset_after
        self._offset_ns: float | None = None
        self._outliers = 0
        self.samples = 0
        self.refused = 0
        self.resets = 0
        self.last_rtt_ns: int | None = None

    @property
    def offset_ns(self) -> float | None:
        """Remote clock minus local clock [ns], None before the first accepted sample."""
        return self._offset_ns

    @property
    def synced(self) -> bool:
        return self._offset_ns is not None

    def request(self, t_local_ns: int) -> tuple[int, int]:
        """(tc1, ts1) of a request sent at ``t_local_ns``."""
        return (0, int(t_local_ns))

    def handle(self, tc1: int, ts1: int, t_rx_ns: int) -> tuple[int, int] | None:
        """Feed a received TIMESYNC. Returns the (tc1, ts1) reply to send for a remote request,
        else None (an answer to ours updates the estimate)."""
        if tc1 == 0:
            return (int(t_rx_ns), int(ts1))
        self.observe(tc1, ts1, t_rx_ns)
        return None

    def observe(self, tc1: int, ts1: int, t_rx_ns: int) -> TimesyncSample | None:
        """Use an answer (``tc1`` remote time, ``ts1`` our request time). Returns the sample
        if accepted."""
        rtt = int(t_rx_ns) - int(ts1)
        if rtt < 0 or rtt > self.max_rtt_ns:
            self.refused += 1
            return None
        off = float(tc1) - (float(ts1) + float(t_rx_ns)) / 2.0
        self.last_rtt_ns = rtt
        self.samples += 1
        if self._offset_ns is None:
            self._offset_ns = off
        elif abs(off - self._offset_ns) > self.reset_threshold_ns:
            self._outliers += 1
            if self._outliers >= self.reset_after:
                self._offset_ns = off
                self._outliers = 0
                self.resets += 1
        else:
            self._outliers = 0
            self._offset_ns += self.alpha * (off - self._offset_ns)
        return TimesyncSample(off, rtt)

    def remote_ns(self, t_local_ns: int) -> int | None:
        """The autopilot's clock [ns] at local time ``t_local_ns`` (None before sync)."""
        if self._offset_ns is None:
            return None
        return int(round(t_local_ns + self._offset_ns))

    def remote_s(self, t_local_s: float) -> float | None:
        """The autopilot's clock [s] at local time ``t_local_s`` (None before sync)."""
        if self._offset_ns is None:
            return None
        return t_local_s + self._offset_ns * 1e-9
