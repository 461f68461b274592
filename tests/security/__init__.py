"""The attacks on a running console: a package, so that the consoles they share
(``conftest.console``, ``conftest.console_token``, package scope) stop after their last test
instead of running on until the session ends."""
