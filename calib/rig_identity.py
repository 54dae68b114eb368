"""Which calibration a result was made with: a fingerprint of a rig's geometry.

``reconstruct`` records it in its report (``rig_sha256``) so that results made with different
calibrations are not mixed (``reconstruct merge`` refuses them).
"""

from __future__ import annotations

import hashlib
import json

from calib.rig import Rig, rig_to_dict

__all__ = ["rig_sha256"]


def rig_sha256(rig: Rig) -> str:
    """SHA-256 (hex) of a rig's geometry: the camera's lens model, intrinsics and image size, the turntable
    and the lasers (planes, axes, steps, colours) as ``fabscan.rig/1`` writes them, in canonical JSON
    (sorted keys, no spaces). Left out: where the files are, the uncertainty and the provenance, so a copy
    of a rig, or one whose covariances were recomputed, has the same fingerprint; any change of a number
    of the geometry gives another."""
    doc = rig_to_dict(rig, rig.camera)
    for key in ("camera", "uncertainty", "provenance", "format"):
        doc.pop(key, None)
    model = rig.load_camera()
    lensmodel, intrinsics = model.intrinsics()
    doc["camera"] = {"lensmodel": lensmodel, "intrinsics": [float(x) for x in intrinsics],
                     "imagersize": [int(x) for x in model.imagersize()]}
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()
