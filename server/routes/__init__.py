"""One router per file; ``server.app`` includes them (``trials`` is added by its own package)."""
