"""The MAVLink ground-station link (tracker issue 7): `GcsLink(cfg, port).start()`.

The loop implements `VehiclePort`; everything else here is the link's own business. See docs/gcs.md.
"""
from .errors import GcsError
from .keyfile import load_key
from .link import GcsLink
from .params import PARAMS, ParamStore
from .port import MODE_NUMBERS, STATE_NUMBERS, VehiclePort, GcsView

__all__ = ["GcsError", "GcsLink", "VehiclePort", "GcsView", "MODE_NUMBERS", "STATE_NUMBERS",
           "PARAMS", "ParamStore", "load_key"]
