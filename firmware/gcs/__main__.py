"""`python -m firmware.gcs [--config F] [--overlay F]`: check the [gcs] settings without the vehicle.

Loads the configuration, reads the key file and param file, opens the endpoint once and closes it.
Prints one line: what would run, or what is wrong (exit 2: configuration, 1: [gcs] / endpoint).
"""
from __future__ import annotations

import argparse
import sys

from firmware.config import ConfigError, load_config

from .errors import GcsError


class _NoVehicle:
    """The check opens the endpoint only; nothing calls the vehicle."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m firmware.gcs", description=__doc__.splitlines()[0])
    ap.add_argument("--config", help="configuration file laid over firmware/config.toml")
    ap.add_argument("--overlay", help="a second file laid over that")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overlay)
    except ConfigError as exc:
        print(f"config: {exc}", file=sys.stderr)
        return 2
    from .link import GcsLink
    g = cfg.gcs
    try:
        link = GcsLink(cfg, _NoVehicle(), overlay=args.overlay)   # type: ignore[arg-type]
        conn = None
        if g.enabled:
            from .endpoint import open_endpoint
            conn = open_endpoint(g.url, g.baud, g.system_id, g.component_id)
            conn.close()
    except GcsError as exc:
        print(f"gcs: {exc}", file=sys.stderr)
        return 1
    store = link.params
    print(f"gcs: {'enabled' if g.enabled else 'disabled'}, {g.url} (system {g.system_id}, component "
          f"{g.component_id}), signing {'on' if link.key else 'off'}, {len(store)} parameters "
          f"{'saved to ' + str(store.param_file) if store.persistent else 'live only'}"
          f"{', GCS required (' + g.failsafe_action + ' after ' + str(g.timeout_s) + ' s)' if g.required else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
