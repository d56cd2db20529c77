# Generated from service/proto/slprnet/v1/pose_estimation.proto by python -m service.tools.gen_proto; do not edit.
# ruff: noqa
# mypy: ignore-errors
# fmt: off
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class DepthEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DEPTH_ENCODING_UNSPECIFIED: _ClassVar[DepthEncoding]
    DEPTH_ENCODING_PNG: _ClassVar[DepthEncoding]
    DEPTH_ENCODING_NPY: _ClassVar[DepthEncoding]
    DEPTH_ENCODING_RAW16: _ClassVar[DepthEncoding]
DEPTH_ENCODING_UNSPECIFIED: DepthEncoding
DEPTH_ENCODING_PNG: DepthEncoding
DEPTH_ENCODING_NPY: DepthEncoding
DEPTH_ENCODING_RAW16: DepthEncoding

class PointCloud(_message.Message):
    __slots__ = ("data", "point_count")
    DATA_FIELD_NUMBER: _ClassVar[int]
    POINT_COUNT_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    point_count: int
    def __init__(self, data: _Optional[bytes] = ..., point_count: _Optional[int] = ...) -> None: ...

class Intrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy", "width", "height")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class DepthImage(_message.Message):
    __slots__ = ("data", "encoding", "intrinsics", "depth_scale", "depth_offset", "depth_invalid")
    DATA_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    INTRINSICS_FIELD_NUMBER: _ClassVar[int]
    DEPTH_SCALE_FIELD_NUMBER: _ClassVar[int]
    DEPTH_OFFSET_FIELD_NUMBER: _ClassVar[int]
    DEPTH_INVALID_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    encoding: DepthEncoding
    intrinsics: Intrinsics
    depth_scale: float
    depth_offset: float
    depth_invalid: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, data: _Optional[bytes] = ..., encoding: _Optional[_Union[DepthEncoding, str]] = ..., intrinsics: _Optional[_Union[Intrinsics, _Mapping]] = ..., depth_scale: _Optional[float] = ..., depth_offset: _Optional[float] = ..., depth_invalid: _Optional[_Iterable[float]] = ...) -> None: ...

class Vector3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Quaternion(_message.Message):
    __slots__ = ("x", "y", "z", "w")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    w: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ..., w: _Optional[float] = ...) -> None: ...

class Box(_message.Message):
    __slots__ = ("min", "max")
    MIN_FIELD_NUMBER: _ClassVar[int]
    MAX_FIELD_NUMBER: _ClassVar[int]
    min: Vector3
    max: Vector3
    def __init__(self, min: _Optional[_Union[Vector3, _Mapping]] = ..., max: _Optional[_Union[Vector3, _Mapping]] = ...) -> None: ...

class EstimateOptions(_message.Message):
    __slots__ = ("roi", "classes", "max_instances", "icp", "max_depth", "min_score", "stop_early", "track", "track_id", "passes")
    ROI_FIELD_NUMBER: _ClassVar[int]
    CLASSES_FIELD_NUMBER: _ClassVar[int]
    MAX_INSTANCES_FIELD_NUMBER: _ClassVar[int]
    ICP_FIELD_NUMBER: _ClassVar[int]
    MAX_DEPTH_FIELD_NUMBER: _ClassVar[int]
    MIN_SCORE_FIELD_NUMBER: _ClassVar[int]
    STOP_EARLY_FIELD_NUMBER: _ClassVar[int]
    TRACK_FIELD_NUMBER: _ClassVar[int]
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    PASSES_FIELD_NUMBER: _ClassVar[int]
    roi: Box
    classes: _containers.RepeatedScalarFieldContainer[str]
    max_instances: int
    icp: bool
    max_depth: float
    min_score: float
    stop_early: bool
    track: bool
    track_id: str
    passes: int
    def __init__(self, roi: _Optional[_Union[Box, _Mapping]] = ..., classes: _Optional[_Iterable[str]] = ..., max_instances: _Optional[int] = ..., icp: _Optional[bool] = ..., max_depth: _Optional[float] = ..., min_score: _Optional[float] = ..., stop_early: _Optional[bool] = ..., track: _Optional[bool] = ..., track_id: _Optional[str] = ..., passes: _Optional[int] = ...) -> None: ...

class EstimatePosesRequest(_message.Message):
    __slots__ = ("cloud", "depth", "options", "frame_id")
    CLOUD_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    cloud: PointCloud
    depth: DepthImage
    options: EstimateOptions
    frame_id: str
    def __init__(self, cloud: _Optional[_Union[PointCloud, _Mapping]] = ..., depth: _Optional[_Union[DepthImage, _Mapping]] = ..., options: _Optional[_Union[EstimateOptions, _Mapping]] = ..., frame_id: _Optional[str] = ...) -> None: ...

class Refinement(_message.Message):
    __slots__ = ("method", "fitness", "inlier_rmse_m", "converged")
    METHOD_FIELD_NUMBER: _ClassVar[int]
    FITNESS_FIELD_NUMBER: _ClassVar[int]
    INLIER_RMSE_M_FIELD_NUMBER: _ClassVar[int]
    CONVERGED_FIELD_NUMBER: _ClassVar[int]
    method: str
    fitness: float
    inlier_rmse_m: float
    converged: bool
    def __init__(self, method: _Optional[str] = ..., fitness: _Optional[float] = ..., inlier_rmse_m: _Optional[float] = ..., converged: _Optional[bool] = ...) -> None: ...

class Detection(_message.Message):
    __slots__ = ("id", "class_name", "score", "visibility", "position", "orientation", "matrix", "refinement", "support", "tracked")
    ID_FIELD_NUMBER: _ClassVar[int]
    CLASS_NAME_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    VISIBILITY_FIELD_NUMBER: _ClassVar[int]
    POSITION_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_FIELD_NUMBER: _ClassVar[int]
    MATRIX_FIELD_NUMBER: _ClassVar[int]
    REFINEMENT_FIELD_NUMBER: _ClassVar[int]
    SUPPORT_FIELD_NUMBER: _ClassVar[int]
    TRACKED_FIELD_NUMBER: _ClassVar[int]
    id: int
    class_name: str
    score: float
    visibility: float
    position: Vector3
    orientation: Quaternion
    matrix: _containers.RepeatedScalarFieldContainer[float]
    refinement: Refinement
    support: int
    tracked: bool
    def __init__(self, id: _Optional[int] = ..., class_name: _Optional[str] = ..., score: _Optional[float] = ..., visibility: _Optional[float] = ..., position: _Optional[_Union[Vector3, _Mapping]] = ..., orientation: _Optional[_Union[Quaternion, _Mapping]] = ..., matrix: _Optional[_Iterable[float]] = ..., refinement: _Optional[_Union[Refinement, _Mapping]] = ..., support: _Optional[int] = ..., tracked: _Optional[bool] = ...) -> None: ...

class ModelRef(_message.Message):
    __slots__ = ("name", "version")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ...) -> None: ...

class Timing(_message.Message):
    __slots__ = ("decode", "queue", "preprocess", "inference", "postprocess", "icp", "total")
    DECODE_FIELD_NUMBER: _ClassVar[int]
    QUEUE_FIELD_NUMBER: _ClassVar[int]
    PREPROCESS_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_FIELD_NUMBER: _ClassVar[int]
    POSTPROCESS_FIELD_NUMBER: _ClassVar[int]
    ICP_FIELD_NUMBER: _ClassVar[int]
    TOTAL_FIELD_NUMBER: _ClassVar[int]
    decode: float
    queue: float
    preprocess: float
    inference: float
    postprocess: float
    icp: float
    total: float
    def __init__(self, decode: _Optional[float] = ..., queue: _Optional[float] = ..., preprocess: _Optional[float] = ..., inference: _Optional[float] = ..., postprocess: _Optional[float] = ..., icp: _Optional[float] = ..., total: _Optional[float] = ...) -> None: ...

class EstimatePosesResponse(_message.Message):
    __slots__ = ("request_id", "model", "frame_id", "units", "detections", "timing_ms", "n_points_input", "n_points_used")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    UNITS_FIELD_NUMBER: _ClassVar[int]
    DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    TIMING_MS_FIELD_NUMBER: _ClassVar[int]
    N_POINTS_INPUT_FIELD_NUMBER: _ClassVar[int]
    N_POINTS_USED_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    model: ModelRef
    frame_id: str
    units: str
    detections: _containers.RepeatedCompositeFieldContainer[Detection]
    timing_ms: Timing
    n_points_input: int
    n_points_used: int
    def __init__(self, request_id: _Optional[str] = ..., model: _Optional[_Union[ModelRef, _Mapping]] = ..., frame_id: _Optional[str] = ..., units: _Optional[str] = ..., detections: _Optional[_Iterable[_Union[Detection, _Mapping]]] = ..., timing_ms: _Optional[_Union[Timing, _Mapping]] = ..., n_points_input: _Optional[int] = ..., n_points_used: _Optional[int] = ...) -> None: ...

class FrameError(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ...) -> None: ...

class StreamPosesResponse(_message.Message):
    __slots__ = ("frame_id", "frame_index", "frames_received", "frames_dropped", "result", "error")
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    FRAMES_RECEIVED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    RESULT_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    frame_id: str
    frame_index: int
    frames_received: int
    frames_dropped: int
    result: EstimatePosesResponse
    error: FrameError
    def __init__(self, frame_id: _Optional[str] = ..., frame_index: _Optional[int] = ..., frames_received: _Optional[int] = ..., frames_dropped: _Optional[int] = ..., result: _Optional[_Union[EstimatePosesResponse, _Mapping]] = ..., error: _Optional[_Union[FrameError, _Mapping]] = ...) -> None: ...

class GetModelInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ClassInfo(_message.Message):
    __slots__ = ("index", "name", "symmetry", "diameter_m")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    SYMMETRY_FIELD_NUMBER: _ClassVar[int]
    DIAMETER_M_FIELD_NUMBER: _ClassVar[int]
    index: int
    name: str
    symmetry: str
    diameter_m: float
    def __init__(self, index: _Optional[int] = ..., name: _Optional[str] = ..., symmetry: _Optional[str] = ..., diameter_m: _Optional[float] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("name", "version", "units", "n_points", "k", "config_hash", "classes", "default_roi", "rotation_stage", "score_calibrated")
    NAME_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    UNITS_FIELD_NUMBER: _ClassVar[int]
    N_POINTS_FIELD_NUMBER: _ClassVar[int]
    K_FIELD_NUMBER: _ClassVar[int]
    CONFIG_HASH_FIELD_NUMBER: _ClassVar[int]
    CLASSES_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_ROI_FIELD_NUMBER: _ClassVar[int]
    ROTATION_STAGE_FIELD_NUMBER: _ClassVar[int]
    SCORE_CALIBRATED_FIELD_NUMBER: _ClassVar[int]
    name: str
    version: str
    units: str
    n_points: int
    k: int
    config_hash: str
    classes: _containers.RepeatedCompositeFieldContainer[ClassInfo]
    default_roi: Box
    rotation_stage: RotationStage
    score_calibrated: bool
    def __init__(self, name: _Optional[str] = ..., version: _Optional[str] = ..., units: _Optional[str] = ..., n_points: _Optional[int] = ..., k: _Optional[int] = ..., config_hash: _Optional[str] = ..., classes: _Optional[_Iterable[_Union[ClassInfo, _Mapping]]] = ..., default_roi: _Optional[_Union[Box, _Mapping]] = ..., rotation_stage: _Optional[_Union[RotationStage, _Mapping]] = ..., score_calibrated: _Optional[bool] = ...) -> None: ...

class RotationStage(_message.Message):
    __slots__ = ("version", "grid_size", "crop_points", "hypotheses", "segment_points")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    GRID_SIZE_FIELD_NUMBER: _ClassVar[int]
    CROP_POINTS_FIELD_NUMBER: _ClassVar[int]
    HYPOTHESES_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_POINTS_FIELD_NUMBER: _ClassVar[int]
    version: str
    grid_size: int
    crop_points: int
    hypotheses: int
    segment_points: int
    def __init__(self, version: _Optional[str] = ..., grid_size: _Optional[int] = ..., crop_points: _Optional[int] = ..., hypotheses: _Optional[int] = ..., segment_points: _Optional[int] = ...) -> None: ...
