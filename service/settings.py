"""Configuration of the pose service: one :class:`Settings` object read from the environment.

Every field can be set by an environment variable named ``SLPRNET_<FIELD>`` (case-insensitive), e.g.
``SLPRNET_MODEL_PATH=/models/slprnet.onnx SLPRNET_MAX_CONCURRENT=2``. ``slprnet serve`` flags override
the environment. Units: bytes, points, seconds.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import Field, PositiveFloat, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from slprnet.pipeline.config import IcpConfig, PostprocessConfig
from slprnet.pipeline.parallel import available_cpus
from slprnet.pipeline.preprocess import roi_tuple
from slprnet.pipeline.types import MAX_PASSES

SHIPPED_MODEL = "artifacts/slprnet.onnx"
MB = 1024 * 1024


def parse_roi_spec(text: str) -> list[float]:
    """``"xmin,ymin,zmin,xmax,ymax,zmax"`` -> six floats (ValueError naming the problem)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(
            f"roi must be 'model', 'none' or six comma-separated numbers, got {text!r}"
        ) from None
    return list(roi_tuple(values, "roi"))


def shipped_model_path() -> Path:
    """The trained model shipped in the ``model_export`` package (may not exist in a bare checkout)."""
    try:
        return Path(str(resources.files("model_export").joinpath(SHIPPED_MODEL)))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[1] / "model_export" / SHIPPED_MODEL


class Settings(BaseSettings):
    """Service settings (environment prefix ``SLPRNET_``).

    Attributes:
        model_path: the ONNX model (default: the shipped one).
        http_host, http_port: HTTP bind address (port 0: any free port).
        grpc_host, grpc_port: gRPC bind address (port 0: any free port).
        intra_op_threads, inter_op_threads: onnxruntime thread counts (default: the CPUs this process may
            use, and 1; sequential execution leaves the cores to one operator at a time).
        max_body_bytes: largest accepted HTTP body (gRPC messages are limited to 64 MB).
        max_points: largest accepted cloud (points) or depth image (pixels).
        max_concurrent: requests estimated at the same time (the inference worker threads; with
            ``processes > 1`` it is ``processes``).
        max_queue: requests allowed to wait for a worker; beyond that the service answers 503 / gRPC
            RESOURCE_EXHAUSTED at once instead of queueing without bound.
        request_timeout_s: longest a request may wait and run before the service gives up on it (503).
        retry_after_s: the ``Retry-After`` advertised with overload answers.
        api_key: when set, required as the ``X-API-Key`` header (HTTP; not on health and metrics) and the
            ``x-api-key`` metadata (gRPC), compared in constant time.
        processes: estimator processes, each pinned to an equal share of the CPUs this process may use
            (:mod:`service.core.processes`): N of them estimate N requests side by side where one process's
            threads cannot, each request with 1/N of the cores (1, the default: estimates run in this
            process on every core, the lowest latency for one client). At most the CPUs; it is then also
            the count of requests estimated at once (``max_concurrent`` must be left unset or equal).
        stream_frames_in_flight: frames of one camera stream estimated side by side, at most the
            requests estimated at once (default: ``processes``, so 1 in one process). A further frame only
            starts while a worker is idle and replies keep the frames' order, so a stream uses the
            workers other clients leave idle; each frame then has fewer cores, so it comes back later
            but more frames come back per second (``benchmarks/RESULTS.md``).
        stream_tracking: a camera stream's frame starts from the poses of the stream's last answer of the
            same ``frame_id``: each part is refined where it was and searched only when the depth no longer
            confirms it there, or it is new, or after the frames ``PostprocessConfig.track_max_frames`` /
            ``track_min_score`` allow (:attr:`EstimateOptions.priors
            <slprnet.pipeline.types.EstimateOptions.priors>`). For a fixed camera; a frame's ``track``
            option overrides it (off for a camera on the arm). A unary request tracks only when it names
            a ``track_id`` (``request_tracks``).
        overlay_requests: answers to HTTP estimate requests the server keeps to draw on demand
            (``GET /v1/requests/{id}/overlay.png``, :mod:`service.core.overlays`); 0 keeps none.
        request_tracks: track ids whose poses the server keeps for requests that name one (HTTP
            ``track_id``, gRPC ``EstimatePoses`` ``options.track_id``: a fixed camera sending one request per
            capture, tracked as a stream's frames are; :mod:`service.core.tracks`), the least recently
            answered forgotten first; 0 turns it off.
        request_track_ttl_s: seconds a track id's poses are kept after its last answer.
        log_level: Python logging level name.
        access_log: log one line per HTTP request.
        warmup: run the model once before reporting ready.
        shutdown_grace_s: on SIGTERM / SIGINT, how long in-flight requests may take to finish.
        pose_search_starts: start rotations of the multi-start pose search per instance
            (:mod:`slprnet.pipeline.hypotheses`); 0 only refines the network's own pose (faster, and as
            accurate once a model regresses rotations well).
        pose_workers: threads that refine one frame's instances side by side, shared by all requests
            (default: the CPUs this process may use).
        pose_alternative_class_prob: also search an instance as each other class this probable near it
            (1 turns it off: faster, and right for single-class bins; requests naming their classes get
            the same effect).
        pose_alternative_refine_ratio: refine an alternative class only if its search fit explains at
            least this fraction of the best class's (0 refines every class searched: slower).
        pose_alternative_skip_fraction: do not search an instance's alternative classes when the search
            as its network class confirms at least this share of the fit's visible side (0: always search
            them; 0.8 saves a few per cent of a mixed bin's time, ``docs/tuning.md``).
        pose_passes: resamplings of each cloud the network votes on (more votes per part; 1 is fastest).
        pose_track_distance_factors: the ICP stages (correspondence distance x diameter, a JSON list in
            the environment: ``SLPRNET_POSE_TRACK_DISTANCE_FACTORS='[0.2, 0.1, 0.05]'``) that refine a
            tracked part's pose from the last frame's (:attr:`IcpConfig.track_distance_factors
            <slprnet.pipeline.config.IcpConfig.track_distance_factors>`): the last stage alone by default;
            a cell whose parts get nudged between frames by more than a centimetre can give the coarse
            stages back, each a generalized ICP per tracked part.
        pose_track_verify_ratio: a tracked part whose earlier pose, unmoved, scores at least this fraction
            of its searched score in the new frame is kept without ICP (:attr:`PostprocessConfig.
            track_verify_ratio <slprnet.pipeline.config.PostprocessConfig.track_verify_ratio>`; 0 refines
            every tracked part).
        pose_rotation_stage: use the model's rotation stage (``slprnet_rotation.onnx`` beside the model)
            when it has one: the pose search starts from its hypotheses; false searches uniform starts.
        pose_calibration: score searched parts by the model's score calibration
            (``slprnet_calibration.json`` beside the model) when it has one: a score is then the
            probability that the pose is right; false reports the search's fit.
        pose_hypotheses: rotation-stage hypotheses per part and class (:attr:`PostprocessConfig.hypotheses
            <slprnet.pipeline.config.PostprocessConfig.hypotheses>`).
        pose_fallback_score: a part whose best pose from the hypotheses scores below this is searched
            again from ``pose_search_starts`` uniform starts (0: never).
        tls_cert, tls_key: PEM certificate chain and private key: both front ends speak TLS only (HTTPS,
            gRPC with TLS) when set; both or neither (:mod:`service.core.tls`).
        tls_client_ca: PEM bundle of the CAs client certificates must chain to: mutual TLS, a client
            without a valid certificate fails the handshake (needs ``tls_cert``).
        default_roi: the crop of a cloud or depth image sent without an ``roi``: ``model`` (the box the
            model's training clouds were cropped to, the bin's cavity of its training cell, if it has one),
            ``none``, or six comma-separated numbers ``xmin,ymin,zmin,xmax,ymax,zmax`` (camera frame,
            metres): set it to your bin's cavity when the camera sees more than the bin.
    """

    model_config = SettingsConfigDict(env_prefix="SLPRNET_", protected_namespaces=(), extra="ignore")

    model_path: Path = Field(default_factory=shipped_model_path)
    http_host: str = "0.0.0.0"
    http_port: int = Field(default=8000, ge=0, le=65535)
    grpc_host: str = "0.0.0.0"
    grpc_port: int = Field(default=50051, ge=0, le=65535)
    intra_op_threads: int = Field(default_factory=available_cpus, ge=1)
    inter_op_threads: int = Field(default=1, ge=1)
    max_body_bytes: int = Field(default=64 * MB, ge=1024)
    max_points: int = Field(default=2_000_000, ge=1)
    max_concurrent: int = Field(default_factory=available_cpus, ge=1)
    max_queue: int = Field(default=8, ge=0)
    request_timeout_s: float = Field(default=120.0, gt=0)
    retry_after_s: int = Field(default=1, ge=1)
    api_key: SecretStr | None = None
    processes: int = Field(default=1, ge=1, le=256)
    stream_frames_in_flight: int | None = Field(default=None, ge=1)
    stream_tracking: bool = True
    request_tracks: int = Field(default=64, ge=0, le=100_000)
    overlay_requests: int = Field(default=16, ge=0, le=1024)
    request_track_ttl_s: float = Field(default=300.0, gt=0)
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"] = "INFO"
    access_log: bool = True
    warmup: bool = True
    shutdown_grace_s: float = Field(default=30.0, ge=0)
    pose_search_starts: int = Field(default=IcpConfig().search_starts, ge=0)
    pose_workers: int = Field(default_factory=available_cpus, ge=1)
    pose_alternative_class_prob: float = Field(
        default=PostprocessConfig().alternative_class_prob, ge=0.0, le=1.0
    )
    pose_alternative_refine_ratio: float = Field(
        default=PostprocessConfig().alternative_refine_ratio, ge=0.0, le=1.0
    )
    pose_alternative_skip_fraction: float = Field(
        default=PostprocessConfig().alternative_skip_fraction, ge=0.0, le=1.0
    )
    pose_passes: int = Field(default=PostprocessConfig().passes, ge=1, le=MAX_PASSES)
    pose_track_distance_factors: tuple[PositiveFloat, ...] = Field(
        default=IcpConfig().track_distance_factors, min_length=1, max_length=8
    )
    pose_track_verify_ratio: float = Field(default=PostprocessConfig().track_verify_ratio, ge=0.0, le=1.0)
    pose_rotation_stage: bool = True
    pose_calibration: bool = True
    pose_hypotheses: int = Field(default=PostprocessConfig().hypotheses, ge=1, le=64)
    pose_fallback_score: float = Field(default=PostprocessConfig().fallback_score, ge=0.0, le=1.0)
    tls_cert: Path | None = None
    tls_key: Path | None = None
    tls_client_ca: Path | None = None
    default_roi: str = "model"

    @field_validator("processes")
    @classmethod
    def _processes_fit_the_cpus(cls, value: int) -> int:
        cpus = available_cpus()
        if value > cpus:
            raise ValueError(
                f"{value} estimator processes need as many CPUs, and this process may use {cpus} "
                "(two pinned to one CPU would only take turns on it)"
            )
        return value

    @model_validator(mode="after")
    def _one_concurrency(self) -> Settings:
        if (
            self.processes > 1
            and "max_concurrent" in self.model_fields_set
            and self.max_concurrent != self.processes
        ):
            raise ValueError(
                f"max_concurrent {self.max_concurrent} with processes {self.processes}: each estimator "
                "process estimates one request at a time, so processes is the concurrency; leave "
                "max_concurrent unset"
            )
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("tls_cert and tls_key go together: set both (TLS) or neither (plain)")
        if self.tls_client_ca is not None and self.tls_cert is None:
            raise ValueError("tls_client_ca (mutual TLS) needs tls_cert and tls_key")
        concurrency = self.concurrency
        if self.stream_frames_in_flight is not None and self.stream_frames_in_flight > concurrency:
            raise ValueError(
                f"stream_frames_in_flight {self.stream_frames_in_flight} exceeds the {concurrency} requests "
                "estimated at once (processes, or max_concurrent with one process): the extra frames would "
                "only wait"
            )
        return self

    @property
    def concurrency(self) -> int:
        """Requests estimated at the same time."""
        return self.processes if self.processes > 1 else self.max_concurrent

    @property
    def stream_depth(self) -> int:
        """Frames of one stream estimated side by side (``stream_frames_in_flight`` or ``processes``)."""
        return self.processes if self.stream_frames_in_flight is None else self.stream_frames_in_flight

    @field_validator("default_roi")
    @classmethod
    def _roi_spec(cls, value: str) -> str:
        value = value.strip().lower()
        if value not in ("model", "none"):
            parse_roi_spec(value)  # raises ValueError with the reason, which pydantic reports
        return value

    def default_roi_box(self) -> str | list[float] | None:
        """``default_roi`` as :class:`~slprnet.pipeline.estimator.PoseEstimator` takes it: ``"model"``,
        None or a box."""
        if self.default_roi == "model":
            return "model"
        return None if self.default_roi == "none" else parse_roi_spec(self.default_roi)

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper(cls, value: object) -> object:
        return value.upper() if isinstance(value, str) else value

    @field_validator("tls_cert", "tls_key", "tls_client_ca", mode="before")
    @classmethod
    def _empty_path_is_none(cls, value: object) -> object:
        return None if value == "" else value

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_is_none(cls, value: object) -> object:
        # SLPRNET_API_KEY= (empty) in a compose file means "no key", not "the empty key".
        return None if value == "" else value

    def api_key_bytes(self) -> bytes | None:
        """The API key as bytes for ``hmac.compare_digest``, or None when no key is required."""
        return None if self.api_key is None else self.api_key.get_secret_value().encode()
