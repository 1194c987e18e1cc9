from hsa_cli.clock import Clock, FastClock, RealClock  # noqa: F401  (moved; re-export shim)
