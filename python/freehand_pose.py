"""freehand's iceoryx2 payloads for Python, and a small subscriber helper.

The daemon (`freehand run`) publishes, under a prefix (`freehand` on the cart):

- ``<prefix>/pose``: one :class:`PoseSample` per frame and per revision;
- ``<prefix>/envelope``: each envelope frame as a slice of float32 with an :class:`EnvelopeHeader`;
- ``<prefix>/status``: :class:`Status`, once a second and on a change of state;
- ``<prefix>/control``: an event service whose event ids are requests (:data:`START_SWEEP`, ...).

Each publish-subscribe service has an event service of the same name, notified after every send.
docs/pose-stream.md documents every field. Needs the Python package ``iceoryx2==0.10.0`` (the same
version as the daemon's: a service refuses other versions).

Quirks of iceoryx2 0.10's Python package handled here: open the daemon's services, never
``open_or_create`` them (a service created with defaults refuses the daemon's history size); a
``Slice`` payload reports its length in bytes (the envelope's length comes from its header).

Example::

    import freehand_pose
    with freehand_pose.Subscription("freehand", "pose") as poses:
        for sample in poses.receive(timeout_s=1.0):
            print(sample.frame, sample.revision, list(sample.corrected_translation_mm))
"""

import ctypes

import iceoryx2 as iox2

# PoseSample.flags
ORIENTATION_INTERPOLATED = 1 << 0
ORIENTATION_EXTRAPOLATED = 1 << 1
ORIENTATION_MISSING = 1 << 2
SENSORLESS_LOST = 1 << 3
MAGNETIC_DISTURBANCE = 1 << 4
SWEEP_START = 1 << 5
SWEEP_END = 1 << 6
FRAMES_DROPPED_BEFORE = 1 << 7
SPEED_BELOW_RANGE = 1 << 8
SPEED_ABOVE_RANGE = 1 << 9

# Control requests (event ids on <prefix>/control)
START_SWEEP = 1
END_SWEEP = 2
RESET = 3

# Status.digitiser_state / Status.sensor_state
WAITING, RUNNING, LOST = 0, 1, 2


class PoseSample(ctypes.Structure):
    """One frame's pose (revision 0 when first published, 1 when its sweep's correction is final)."""

    _fields_ = [
        ("frame", ctypes.c_uint64),
        ("acquired_ns", ctypes.c_uint64),
        ("published_ns", ctypes.c_uint64),
        ("revision", ctypes.c_uint32),
        ("sweep", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
        ("sensorless_translation_mm", ctypes.c_double * 3),
        ("sensorless_rotation_wxyz", ctypes.c_double * 4),
        ("corrected_translation_mm", ctypes.c_double * 3),
        ("corrected_rotation_wxyz", ctypes.c_double * 4),
        ("elevation_sd_mm", ctypes.c_double),
        ("tilt_sd_rad", ctypes.c_double),
        ("yaw_sd_rad", ctypes.c_double),
        ("quality", ctypes.c_double),
    ]

    @staticmethod
    def type_name() -> str:
        return "freehand::PoseSample"


class EnvelopeHeader(ctypes.Structure):
    """The user header of an envelope sample: vectors x samples float32 intensities follow."""

    _fields_ = [
        ("frame", ctypes.c_uint64),
        ("acquired_ns", ctypes.c_uint64),
        ("vectors", ctypes.c_uint32),
        ("samples", ctypes.c_uint32),
        ("vector_pitch_mm", ctypes.c_double),
        ("sample_spacing_mm", ctypes.c_double),
    ]

    @staticmethod
    def type_name() -> str:
        return "freehand::EnvelopeHeader"


class Status(ctypes.Structure):
    """Counters of every stage."""

    _fields_ = [
        (name, ctypes.c_uint64)
        for name in (
            "published_ns",
            "uptime_ns",
            "rf_frames",
            "rf_lost",
            "rf_torn",
            "rf_reattached",
            "rf_dropped",
            "sensor_samples",
            "sensor_dropped",
            "sensor_checksum_errors",
            "sensor_gaps",
            "sensor_link_losses",
            "sensor_queue_dropped",
            "tracked",
            "orientation_interpolated",
            "orientation_extrapolated",
            "orientation_missing",
            "sensorless_lost",
            "poses_published",
            "poses_dropped",
            "envelopes_published",
        )
    ] + [
        (name, ctypes.c_uint32)
        for name in (
            "digitiser_state",
            "sensor_state",
            "sweep",
            "in_sweep",
            "calibrated",
            "reserved",
        )
    ] + [
        ("r_sb_wxyz", ctypes.c_double * 4),
        ("sensor_offset_s", ctypes.c_double),
        ("sensor_clock_ppm", ctypes.c_double),
    ]

    @staticmethod
    def type_name() -> str:
        return "freehand::Status"


def as_dict(value: ctypes.Structure) -> dict:
    """A payload as a plain dict (arrays as lists)."""
    out = {}
    for name, _ in value._fields_:
        v = getattr(value, name)
        out[name] = list(v) if isinstance(v, ctypes.Array) else v
    return out


class Subscription:
    """A subscriber of one of the daemon's services, with the listener of its event service.

    ``stream`` is "pose", "status" or "envelope". The daemon must be running (its services are
    opened, not created).
    """

    def __init__(self, prefix: str, stream: str):
        self.stream = stream
        self.node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
        name = iox2.ServiceName.new(f"{prefix}/{stream}")
        builder = self.node.service_builder(name)
        if stream == "pose":
            service = builder.publish_subscribe(PoseSample).open()
        elif stream == "status":
            service = builder.publish_subscribe(Status).open()
        elif stream == "envelope":
            service = (
                builder.publish_subscribe(iox2.Slice[ctypes.c_float])
                .user_header(EnvelopeHeader)
                .open()
            )
        else:
            raise ValueError(f"stream {stream!r}: expected pose, status or envelope")
        self.subscriber = service.subscriber_builder().create()
        event = self.node.service_builder(name).event().open()
        self.listener = event.listener_builder().create()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        for port in ("listener", "subscriber"):
            p = getattr(self, port, None)
            if p is not None:
                p.delete()
                setattr(self, port, None)

    def _drain(self):
        out = []
        while True:
            sample = self.subscriber.receive()
            if sample is None:
                return out
            if self.stream == "envelope":
                header = EnvelopeHeader.from_buffer_copy(sample.user_header().contents)
                n = header.vectors * header.samples
                # The slice's length is reported in bytes in 0.10: the header says how many.
                data = (ctypes.c_float * n).from_address(sample.payload().as_ptr())
                out.append((header, list(data)))
            else:
                payload = sample.payload().contents
                out.append(type(payload).from_buffer_copy(payload))
            sample.delete()

    def receive(self, timeout_s: float = 1.0) -> list:
        """Everything received, waiting up to ``timeout_s`` for a notification when nothing is
        there yet. Pose and status samples are copies; envelope samples (header, values)."""
        out = self._drain()
        if not out:
            self.listener.timed_wait(iox2.Duration.from_secs_f64(timeout_s))
            out = self._drain()
        return out


def send_control(prefix: str, request: int) -> None:
    """Sends a control request (:data:`START_SWEEP`, :data:`END_SWEEP`, :data:`RESET`)."""
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    event = node.service_builder(iox2.ServiceName.new(f"{prefix}/control")).event().open()
    notifier = event.notifier_builder().create()
    notifier.notify_with_custom_event_id(iox2.EventId.new(request))
    notifier.delete()
