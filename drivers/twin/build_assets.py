"""Build-time derivation of the twin's head asset from a real face photo.

Runs MediaPipe's face landmarker once on ``skimage.data.astronaut()`` and stores the 478
landmarks (normalised image x, y and MediaPipe's relative z) and the facial transformation
matrix under ``assets/``. The renderer only reads the small ``.npz``; MediaPipe is not needed at
render time. Run ``python -m gazetable.drivers.twin.build_assets`` to rebuild.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

ASSET_DIR = Path(__file__).parent / "assets"
LANDMARKS_ASSET = ASSET_DIR / "astronaut_landmarks.npz"


def build_landmarks_asset(*, out_path: Path = LANDMARKS_ASSET) -> Path:
    """Detect the astronaut's face landmarks and save them with the photo's head rotation."""
    import mediapipe as mp
    import skimage.data
    from mediapipe.tasks.python import BaseOptions, vision

    from gazetable.core.models import require_model

    img = np.ascontiguousarray(skimage.data.astronaut())
    opts = vision.FaceLandmarkerOptions(base_options=BaseOptions(model_asset_path=str(require_model())),
                                        output_facial_transformation_matrixes=True, num_faces=1)
    landmarker = vision.FaceLandmarker.create_from_options(opts)
    try:
        res = landmarker.detect(mp.Image(image_format=mp.ImageFormat.SRGB, data=img))
    finally:
        landmarker.close()  # its __del__ fails at interpreter exit
    if not res.face_landmarks:
        raise RuntimeError("face landmarker found no face in skimage.data.astronaut()")
    lms = np.array([[p.x, p.y, p.z] for p in res.face_landmarks[0]], dtype=np.float64)
    T = np.asarray(res.facial_transformation_matrixes[0], dtype=np.float64)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out_path, landmarks=lms, transform=T, image_size=np.array(img.shape[:2]))
    logger.info("wrote %s (%d landmarks)", out_path, len(lms))
    return out_path


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    print(build_landmarks_asset())
