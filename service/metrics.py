"""Prometheus metrics of one app (own registry, so several apps can live in one process)."""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics, generate_latest

disable_created_metrics()  # no *_created series: they are noise for these counters

_LATENCY_BUCKETS = (0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.033, 0.05, 0.1, 0.25, 0.5, 1.0)
_SOLVE_BUCKETS = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.008, 0.012, 0.02, 0.05, 0.1, 0.5)


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.steps = Counter("servoplan_steps", "servo steps answered, by status", ["status"], registry=r)
        self.step_latency = Histogram("servoplan_step_latency_seconds", "service time of one step (validation to answer)", buckets=_LATENCY_BUCKETS, registry=r)
        self.solve_time = Histogram("servoplan_solve_seconds", "MPC solve time per step (all solves of the step)", buckets=_SOLVE_BUCKETS, registry=r)
        self.stops = Counter("servoplan_stops", "steps answered with a stop (qdot = 0), by reason", ["reason"], registry=r)
        self.live_sessions = Gauge("servoplan_live_sessions", "sessions that are active (not halted, not ended)", registry=r)
        self.sessions_created = Counter("servoplan_sessions_created", "sessions created", registry=r)
        self.sessions_halted = Counter("servoplan_sessions_halted", "sessions halted by the watchdog", registry=r)
        self.rejected = Counter("servoplan_rejected_requests", "requests answered with a 4xx, by status", ["status"], registry=r)
        self.recording_dropped = Counter("servoplan_recording_dropped_steps", "answered steps not recorded: the session's recorder queue was full", registry=r)
        self.roadmaps = Gauge("servoplan_roadmaps", "roadmaps loaded", registry=r)

    def observe_step(self, status: str, reason: str, latency_s: float, timings_ms: dict[str, float]) -> None:
        """Count one answered step: by status, its latency, its solve time, and the stop reason."""
        self.steps.labels(status).inc()
        self.step_latency.observe(latency_s)
        solve = sum(v for k, v in timings_ms.items() if k.startswith("solve") and isinstance(v, (int, float)))
        if solve > 0:
            self.solve_time.observe(solve / 1e3)
        if status not in ("moving", "recovering"):
            self.stops.labels(reason or status).inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)
