"""The HTTP routes, one router per resource: ``health`` (liveness, metrics), ``roadmaps``, ``sessions``."""
