"""A node's status and log lines: ``/diagnostics`` (``Diagnostics``), log-on-change (``Throttle``)
and a log level chosen at run time (``log_at``)."""

from __future__ import annotations

from orbital_manipulation.ros.interfaces import absolute


def log_at(logger, level: str, text: str) -> None:
    """Log at a level chosen at run time. (rclpy refuses one call site logging at different
    severities - "Logger severity cannot be changed between calls" - so each level has its own.)"""
    if level == "debug":
        logger.debug(text)
    elif level == "info":
        logger.info(text)
    elif level == "warn":
        logger.warning(text)
    elif level == "error":
        logger.error(text)
    else:
        logger.fatal(text)


class Diagnostics:
    """The node's typed status on ``/diagnostics`` (diagnostic_msgs/DiagnosticArray, one
    DiagnosticStatus named after the node), as ROS 2 tools (rqt_runtime_monitor, Foxglove,
    diagnostic_aggregator) expect: ``level`` OK / WARN / ERROR, a ``message`` and key-values.

    ``update(level, message, values)`` is cheap (call it from any loop, even at 1 kHz):
    ``values`` is a callable returning ``{key: value}``, evaluated only when published. The
    status is published every ``period`` s and at once when level or message change (at most
    every ``min_interval`` s; a change inside it goes out with the next publication).
    """

    OK, WARN, ERROR = 0, 1, 2

    def __init__(self, node, hardware_id: str = "orbital_manipulation", period: float = 1.0,
                 min_interval: float = 0.1):
        import time

        from diagnostic_msgs.msg import DiagnosticArray

        # here, not at the top: ros/node.py (and the cli's clients) need no numpy conversions
        from orbital_manipulation.ros.msgs import STREAM_PUB

        self._clock = time.monotonic
        self.node = node
        self.name = node.get_fully_qualified_name().lstrip("/")
        self.hardware_id = hardware_id
        self.min_interval = min_interval
        self.pub = node.create_publisher(DiagnosticArray, absolute("/diagnostics"), STREAM_PUB)
        self.level, self.message, self.values = self.OK, "starting", None
        self._sent = None            # (level, message) last published
        self._sent_at = -1e9
        node.create_timer(period, self.publish)

    def update(self, level: int, message: str, values=None) -> None:
        self.level, self.message = level, message
        if values is not None:
            self.values = values
        if (level, message) != self._sent and self._clock() - self._sent_at >= self.min_interval:
            self.publish()

    def publish(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        status = DiagnosticStatus(level=bytes([self.level]), name=self.name, message=self.message,
                                  hardware_id=self.hardware_id)
        try:
            values = self.values() if callable(self.values) else (self.values or {})
        except Exception as exc:  # noqa: BLE001 - a status must never take the node down
            values = {"values_error": f"{type(exc).__name__}: {exc}"}
        status.values = [KeyValue(key=str(k), value=_kv_text(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.pub.publish(msg)
        self._sent, self._sent_at = (self.level, self.message), self._clock()


def _kv_text(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


class Throttle:
    """Log a message when it changes, and a repeated one at most every ``period`` seconds."""

    def __init__(self, period: float = 2.0):
        import time

        self._clock = time.monotonic
        self.period = period
        self._last = {}

    def __call__(self, key, text) -> bool:
        now = self._clock()
        last = self._last.get(key)
        if last is None or last[0] != text or now - last[1] >= self.period:
            self._last[key] = (text, now)
            return True
        return False

    def reset(self, key) -> None:
        self._last.pop(key, None)
