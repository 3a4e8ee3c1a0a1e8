"""Line detection: the AINS paper's colour-blob method (`paper`) and an allocation-free `fast` one.

    from firmware.vision import LineDetector
    det = LineDetector(config).detect(frame_bgr)   # the same Detection object every call

`python -m firmware.vision IMAGE...` runs it offline (see `firmware/vision/__main__.py`).
"""
from firmware.vision.detector import MODES, LineDetector, VisionError
from firmware.vision.record import Detection, ProfileResult

__all__ = ["LineDetector", "Detection", "ProfileResult", "VisionError", "MODES"]
