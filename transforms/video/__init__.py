"""Video and 2D-keypoint queries -> `Motion` (Beam-free: numpy, scipy, OpenCV, onnxruntime).

    from mocap_retrieval.transforms.video import VideoPoseEstimator, video_to_motion
    est = VideoPoseEstimator()                       # one BlazePose session per process
    motion = est.motion_from_video("query.mp4")      # 33 BlazePose world landmarks, y-up, metres

    from mocap_retrieval.transforms.video import KeypointLifter, motion_from_keypoint_file
    motion = motion_from_keypoint_file("openpose_frames/", lifter=KeypointLifter())  # Human3.6M-16

    from mocap_retrieval.transforms.video import motion_to_bvh
    text = motion_to_bvh(motion)

Modules: decode (OpenCV decoding + sampling + limits), detect (HOG people detector + NMS), pose
(BlazePose landmark model, crop geometry), track (single-person tracking), smoothing (gaps,
Gaussian, axes, Motion), estimator (the video pipeline), keypoints (OpenPose JSON / npz readers,
mapping to Human3.6M), lift (the SemGCN lifter), bvh_export, models (model dir resolution and
fetching). See each module's docstring for the choices made.
"""

from .bvh_export import motion_to_bvh
from .decode import VideoLimits, VideoStream, decode_video, decode_video_bytes, is_video_name
from .detect import HogPersonDetector
from .estimator import VideoOptions, VideoPoseEstimator, VideoPoses, video_to_motion
from .keypoints import H36M16, Keypoints2D, read_keypoints, to_h36m16
from .lift import KeypointLifter, keypoints_to_motion, motion_from_keypoint_file
from .models import default_model_dir, fetch_models, landmark_model_path, lifter_model_path
from .pose import LandmarkModel, TFLitePoseModel, load_landmark_model
from .smoothing import BLAZEPOSE_NAMES

__all__ = [
    "BLAZEPOSE_NAMES",
    "H36M16",
    "HogPersonDetector",
    "KeypointLifter",
    "Keypoints2D",
    "LandmarkModel",
    "TFLitePoseModel",
    "VideoLimits",
    "VideoOptions",
    "VideoPoseEstimator",
    "VideoPoses",
    "VideoStream",
    "decode_video",
    "decode_video_bytes",
    "default_model_dir",
    "fetch_models",
    "is_video_name",
    "keypoints_to_motion",
    "landmark_model_path",
    "lifter_model_path",
    "load_landmark_model",
    "motion_from_keypoint_file",
    "motion_to_bvh",
    "read_keypoints",
    "to_h36m16",
    "video_to_motion",
]
