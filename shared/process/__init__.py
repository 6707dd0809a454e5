"""Process plumbing: strict TOML config, the CLI conventions, the fix-health rule, log-once, the
camera port protocol, UTC from the autopilot, preflight checks, systemd units. Standard library
(pyserial for ``preflight``); of the project :mod:`shared.geometry`, and of :mod:`shared.mavlink`
the signing keys (config, CLI) and ``FixHealth`` (health)."""
