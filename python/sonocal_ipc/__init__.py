"""sonocal's live message contract for Python acquisition processes (docs/formats.md, "Live
messages"; docs/python.md): ctypes twins of every message and the frame header, with the type
names the Rust side registers, the service openers with sonocal's settings (a service first
created with iceoryx2's defaults would make `sonocal serve` fail to open it), the wake-up
events, and `publish_frame` / `publish_pose`.

The layouts are pinned by ipc/layout.json: the Rust test `layouts_match_layout_json`
(ipc/src/lib.rs) and tests/python/test_sonocal_ipc.py check the same numbers.

    import sonocal_ipc
    stack = sonocal_ipc.Acquisition("sonocal", width=640, height=480)
    stack.publish_pose(sequence=1, timestamp_ns=t, quaternion=(w, x, y, z), translation=(x, y, z))
    stack.publish_frame(sequence=1, frame=k, timestamp_ns=t, pixels=img)  # 8-bit, row-major
"""

import ctypes

import iceoryx2 as iox2

__all__ = [
    "FrameHeader", "PoseMsg", "PhaseMsg", "CycleMsg", "MAX_MARKERS", "FRAME_QUEUE", "POSE_QUEUE",
    "RESULT_QUEUE", "MAX_PUBLISHERS", "MAX_SUBSCRIBERS", "MAX_FRAME_BYTES", "STOP_NAMES",
    "open_node", "frames_service", "poses_service", "phases_service", "cycles_service",
    "engine_wake", "results_wake", "wall_ns", "Acquisition", "MESSAGES",
]

# The contract's constants (ipc/src/lib.rs).
MAX_MARKERS = 8
FRAME_QUEUE = 120
POSE_QUEUE = 256
RESULT_QUEUE = 256
MAX_PUBLISHERS = 4
MAX_SUBSCRIBERS = 8
MAX_FRAME_BYTES = 4096 * 4096
STOP_NAMES = ("none", "target", "stagnation", "max_iter")

u32, u64, f64 = ctypes.c_uint32, ctypes.c_uint64, ctypes.c_double


class FrameHeader(ctypes.Structure):
    """A frame's user header (the payload is the row-major 8-bit pixels)."""
    _fields_ = [
        ("sequence", u32), ("frame", u32), ("width", u32), ("height", u32),
        ("timestamp_ns", u64), ("sample", u64), ("published_ns", u64),
    ]

    @staticmethod
    def type_name():
        return "sonocal::FrameHeader"


class PoseMsg(ctypes.Structure):
    """One tracker sample: NDI quaternion (w, x, y, z), translation in mm; status 0 = valid."""
    _fields_ = [
        ("sequence", u32), ("status", u32), ("timestamp_ns", u64), ("sample", u64),
        ("published_ns", u64), ("quaternion", f64 * 4), ("translation", f64 * 3),
    ]

    @staticmethod
    def type_name():
        return "sonocal::PoseMsg"


class PhaseMsg(ctypes.Structure):
    """One recalibrated phase, as `serve` publishes it."""
    _fields_ = [
        ("cycle", u32), ("phase", u32), ("solved", u32), ("stop", u32), ("iterations", u32),
        ("marker_count", u32 * 2), ("found_mask", u32 * 2), ("pad", u32),
        ("theta_rad", f64), ("axis", f64 * 3), ("rotation_vector", f64 * 3), ("fitness", f64),
        ("markers_px", ((f64 * 2) * MAX_MARKERS) * 2), ("image_to_breast", (f64 * 16) * 2),
        ("latency_ns", u64), ("published_ns", u64), ("frames_dropped", u64), ("rejected", u64),
    ]

    @staticmethod
    def type_name():
        return "sonocal::PhaseMsg"


class CycleMsg(ctypes.Structure):
    """One completed cycle's evaluation (NaN where a number does not exist)."""
    _fields_ = [
        ("cycle", u32), ("solved", u32), ("lopo_cr_mm", f64), ("lopo_tre_mm", f64),
        ("cross_cr_mm", f64), ("cross_tre_mm", f64), ("frames", u64), ("frames_dropped", u64),
        ("rejected", u64), ("estimated", u32), ("identified", u32), ("offset_mm", f64),
        ("offset_ci95_mm", f64 * 2), ("lag_s", f64), ("lag_ci95_s", f64 * 2), ("applied", u32),
        ("reserved", u32),
    ]

    @staticmethod
    def type_name():
        return "sonocal::CycleMsg"


MESSAGES = (FrameHeader, PoseMsg, PhaseMsg, CycleMsg)


def wall_ns():
    """Wall clock, ns since the Unix epoch (what `published_ns` holds)."""
    import time
    return time.time_ns()


def open_node(role):
    """An iceoryx2 node named after its role; SIGINT/SIGTERM are left to Python."""
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    return iox2.NodeBuilder.new().name(iox2.NodeName.new(role)).create(iox2.ServiceType.Ipc)


def _name(prefix, leaf):
    return iox2.ServiceName.new(f"{prefix.rstrip('/')}/{leaf}")


def _fixed(node, prefix, leaf, t, queue):
    return (node.service_builder(_name(prefix, leaf)).publish_subscribe(t)
            .enable_safe_overflow(True).subscriber_max_buffer_size(queue).history_size(0)
            .max_publishers(MAX_PUBLISHERS).max_subscribers(MAX_SUBSCRIBERS).open_or_create())


def frames_service(node, prefix="sonocal"):
    """`P/frames`: `[u8]` payloads with a FrameHeader, as ipc::frames_service opens it."""
    return (node.service_builder(_name(prefix, "frames"))
            .publish_subscribe(iox2.Slice[ctypes.c_uint8]).user_header(FrameHeader)
            .enable_safe_overflow(True).subscriber_max_buffer_size(FRAME_QUEUE).history_size(0)
            .max_publishers(MAX_PUBLISHERS).max_subscribers(MAX_SUBSCRIBERS).open_or_create())


def poses_service(node, prefix="sonocal"):
    return _fixed(node, prefix, "poses", PoseMsg, POSE_QUEUE)


def phases_service(node, prefix="sonocal"):
    return _fixed(node, prefix, "phases", PhaseMsg, RESULT_QUEUE)


def cycles_service(node, prefix="sonocal"):
    return _fixed(node, prefix, "cycles", CycleMsg, RESULT_QUEUE)


def _wake(node, prefix, leaf, notifiers):
    return (node.service_builder(_name(prefix, leaf)).event().max_notifiers(notifiers)
            .max_listeners(MAX_SUBSCRIBERS).open_or_create())


def engine_wake(node, prefix="sonocal"):
    """`P/wake/engine`: acquisition notifies after each frame or pose."""
    return _wake(node, prefix, "wake/engine", 2 * MAX_PUBLISHERS)


def results_wake(node, prefix="sonocal"):
    """`P/wake/results`: the engine notifies after each result."""
    return _wake(node, prefix, "wake/results", MAX_PUBLISHERS)


class Acquisition:
    """The frames and poses publishers of one acquisition process, and the engine's wake-up.

    Never blocks on a slow engine: a full queue loses its oldest sample (the `sample` numbers
    show the gap), as `sonocal acquire` does.
    """

    def __init__(self, prefix="sonocal", width=640, height=480, role="sonocal-acquire-py"):
        if not (0 < width * height <= MAX_FRAME_BYTES):
            raise ValueError(f"a {width}x{height} frame is outside 1..={MAX_FRAME_BYTES} bytes")
        self.width, self.height = width, height
        self.node = open_node(role)
        self._frames = frames_service(self.node, prefix)
        self._poses = poses_service(self.node, prefix)
        self._wake = engine_wake(self.node, prefix)
        self.frame_publisher = (self._frames.publisher_builder()
                                .initial_max_slice_len(width * height)
                                .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo)
                                .backpressure_strategy(iox2.BackpressureStrategy.DiscardData)
                                .max_loaned_samples(2).create())
        self.pose_publisher = (self._poses.publisher_builder()
                               .backpressure_strategy(iox2.BackpressureStrategy.DiscardData)
                               .create())
        self.notifier = self._wake.notifier_builder().create()
        self.frame_sample = 0
        self.pose_sample = 0

    def publish_frame(self, sequence, frame, timestamp_ns, pixels):
        """Sends one frame: `pixels` row-major 8-bit (bytes, bytearray, or a numpy uint8 array
        of height x width), copied once into shared memory."""
        n = self.width * self.height
        data = memoryview(pixels).cast("B") if not isinstance(pixels, (bytes, bytearray)) else pixels
        if len(data) != n:
            raise ValueError(f"frame {frame}: {len(data)} bytes, a {self.width}x{self.height} frame has {n}")
        if sequence not in (1, 2):
            raise ValueError(f"sequence {sequence}: 1 or 2")
        sample = self.frame_publisher.loan_slice_uninit(n)
        ctypes.memmove(sample.payload_ptr, bytes(data) if isinstance(data, memoryview) else data, n)
        h = sample.user_header().contents
        h.sequence, h.frame, h.width, h.height = sequence, frame, self.width, self.height
        h.timestamp_ns, h.sample, h.published_ns = timestamp_ns, self.frame_sample, wall_ns()
        self.frame_sample += 1
        sample.assume_init().send()
        self.notifier.notify()

    def publish_pose(self, sequence, timestamp_ns, quaternion, translation, status=0):
        """Sends one tracker sample: NDI quaternion (w, x, y, z), translation in mm."""
        if sequence not in (1, 2):
            raise ValueError(f"sequence {sequence}: 1 or 2")
        m = PoseMsg(sequence=sequence, status=status, timestamp_ns=timestamp_ns,
                    sample=self.pose_sample, published_ns=wall_ns(),
                    quaternion=(f64 * 4)(*quaternion), translation=(f64 * 3)(*translation))
        self.pose_sample += 1
        self.pose_publisher.send_copy(m)
        self.notifier.notify()

    def close(self):
        """Drops the ports (their shared memory goes with the last user)."""
        for a in ("notifier", "frame_publisher", "pose_publisher", "_wake", "_frames", "_poses", "node"):
            obj = getattr(self, a, None)
            if obj is not None and hasattr(obj, "delete"):
                obj.delete()
            setattr(self, a, None)
