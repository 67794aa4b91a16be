"""Server-side reprojection for clients that cannot counter-rotate their screen.

A head-locked screen shows the image as if the camera looked where the
operator's head looks. A frame captured while the neck lagged looked
elsewhere, by ``q_diff`` (:mod:`video.compensation`): the camera at capture
seen from the operator's head. Warping the frame by the rotation-only
homography

    H = K  C^T R_diff C  K^-1            (source pixel -> head-locked pixel)

puts every pixel where the operator's head would have seen it; ``C`` is the
optical frame (z forward, x right, y down) in the head-camera frame
(REP-103), a fixed mount. Exact for a rotation about the camera's centre
and for distant scenery; the neck turns the camera about axes a few cm
behind its centre, so near objects keep a small parallax. Pixels the camera
did not see come out black.
"""

from __future__ import annotations

from typing import cast

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinematics.robot_interface import CameraIntrinsics
from kinematics.rotations import quaternion_to_matrix
from video.errors import InvalidFrameError

FloatArray = NDArray[np.float64]

#: The REP-103 optical convention: optical z = camera x (forward), optical x = -y (right), optical y = -z (down).
OPTICAL_IN_CAMERA: FloatArray = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
OPTICAL_IN_CAMERA.setflags(write=False)


def reprojection_homography(
    intrinsics: CameraIntrinsics, q_diff: ArrayLike, optical_in_camera: ArrayLike = OPTICAL_IN_CAMERA
) -> FloatArray:
    """``H`` (3, 3) mapping a captured pixel to where a head-locked screen must show it.

    Args:
        intrinsics: the frame's pinhole model (of the image being warped).
        q_diff: the camera at capture seen from the operator's head (``q_operator^-1 * q_robot``).
        optical_in_camera: the optical frame in the head-camera frame.
    """
    K = intrinsics.matrix()
    C = np.asarray(optical_in_camera, dtype=np.float64)
    R_opt = C.T @ quaternion_to_matrix(q_diff) @ C
    return K @ R_opt @ np.linalg.inv(K)


def reproject(
    image: NDArray[np.uint8],
    intrinsics: CameraIntrinsics,
    q_diff: ArrayLike,
    optical_in_camera: ArrayLike = OPTICAL_IN_CAMERA,
    interpolation: int = cv2.INTER_LINEAR,
) -> NDArray[np.uint8]:
    """The frame as a head-locked screen must show it (same size; unseen pixels black).

    Raises:
        InvalidFrameError: the image does not match the intrinsics' size, or is empty.
    """
    h, w = image.shape[:2]
    if h == 0 or w == 0:
        raise InvalidFrameError("cannot reproject an empty image")
    if (w, h) != (intrinsics.width, intrinsics.height):
        raise InvalidFrameError(f"image is {w}x{h} but its intrinsics are for {intrinsics.width}x{intrinsics.height}")
    H = reprojection_homography(intrinsics, q_diff, optical_in_camera)
    warped = cv2.warpPerspective(image, H, (w, h), flags=interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return cast(NDArray[np.uint8], warped)  # OpenCV keeps the input's dtype; its stubs do not say so
