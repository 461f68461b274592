"""The fuzz and fault tests: a package, so that the console they share
(``conftest.live_server``, package scope) stops after their last test instead of running on
until the session ends."""
