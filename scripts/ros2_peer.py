"""A ROS 2 peer on Eclipse Cyclone DDS, for tests/ros2.rs and `rcfusion bench --mode ros2`.

It speaks ROS 2's wire types by their DDS names (`sensor_msgs::msg::dds_::Image_` on
`rt/<topic>`), as any ROS 2 node on Cyclone DDS does, without a ROS installation.
"""

import json
import sys
import time
from dataclasses import dataclass, field

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float64, int32, sequence, uint8, uint32
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]


@dataclass
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: uint32
    y_offset: uint32
    height: uint32
    width: uint32
    do_rectify: bool


@dataclass
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header
    height: uint32
    width: uint32
    distortion_model: str
    d: sequence[float64]
    k: array[float64, 9]
    r: array[float64, 9]
    p: array[float64, 12]
    binning_x: uint32
    binning_y: uint32
    roi: RegionOfInterest


@dataclass
class Point2D(IdlStruct, typename="vision_msgs::msg::dds_::Point2D_"):
    x: float64
    y: float64


@dataclass
class Pose2D(IdlStruct, typename="vision_msgs::msg::dds_::Pose2D_"):
    position: Point2D
    theta: float64


@dataclass
class BoundingBox2D(IdlStruct, typename="vision_msgs::msg::dds_::BoundingBox2D_"):
    center: Pose2D
    size_x: float64
    size_y: float64


@dataclass
class ObjectHypothesis(IdlStruct, typename="vision_msgs::msg::dds_::ObjectHypothesis_"):
    class_id: str
    score: float64


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class ObjectHypothesisWithPose(
    IdlStruct, typename="vision_msgs::msg::dds_::ObjectHypothesisWithPose_"
):
    hypothesis: ObjectHypothesis
    pose: PoseWithCovariance


@dataclass
class Detection2D(IdlStruct, typename="vision_msgs::msg::dds_::Detection2D_"):
    header: Header
    results: sequence[ObjectHypothesisWithPose]
    bbox: BoundingBox2D
    id: str


@dataclass
class Detection2DArray(IdlStruct, typename="vision_msgs::msg::dds_::Detection2DArray_"):
    header: Header
    detections: sequence[Detection2D]


def stamp(t):
    """Seconds as a ROS time."""
    sec = int(t)
    return Time(sec, int(round((t - sec) * 1e9)))


def stamp_seconds(time_):
    return time_.sec + time_.nanosec * 1e-9


def header(t, frame_id="camera_color_optical_frame"):
    return Header(stamp(t), frame_id)


def colour_image(t, width, height, rgb, encoding="rgb8"):
    """An Image of `rgb` (bytes, row-major RGB); bgr8 swaps the channels."""
    if encoding == "bgr8":
        swapped = bytearray(rgb)
        swapped[0::3], swapped[2::3] = rgb[2::3], rgb[0::3]
        rgb = bytes(swapped)
    return Image(header(t), height, width, encoding, 0, width * 3, rgb)


def depth_image(t, width, height, mm, encoding="16UC1"):
    """An Image of `mm` (a list of millimetres): 16UC1, or 32FC1 in metres."""
    import struct

    if encoding == "32FC1":
        data = struct.pack(f"<{len(mm)}f", *[v / 1000.0 for v in mm])
        return Image(header(t), height, width, encoding, 0, width * 4, data)
    data = struct.pack(f"<{len(mm)}H", *mm)
    return Image(header(t), height, width, encoding, 0, width * 2, data)


def camera_info(t, width, height, fx, fy, cx, cy):
    k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return CameraInfo(
        header(t), height, width, "plumb_bob", [0.0] * 5, k,
        [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], p, 0, 0,
        RegionOfInterest(0, 0, 0, 0, False),
    )


def regions(t, boxes, ids=None):
    """A Detection2DArray of [x, y, w, h] pixel boxes, as a detector publishes them."""
    zero_pose = PoseWithCovariance(
        Pose(Point(0.0, 0.0, 0.0), Quaternion(0.0, 0.0, 0.0, 1.0)), [0.0] * 36
    )
    detections = []
    for i, (x, y, w, h) in enumerate(boxes):
        bbox = BoundingBox2D(Pose2D(Point2D(x + w / 2, y + h / 2), 0.0), float(w), float(h))
        hypothesis = ObjectHypothesisWithPose(ObjectHypothesis("object", 1.0), zero_pose)
        detections.append(
            Detection2D(header(t), [hypothesis], bbox, ids[i] if ids else str(i))
        )
    return Detection2DArray(header(t), detections)


class Peer:
    """Writers for the node's inputs and a reader of its detections."""

    def __init__(self, domain, topics):
        self.participant = DomainParticipant(domain)
        reliable = Qos(
            Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1)),
            Policy.History.KeepLast(64),
        )

        def writer(name, kind):
            return DataWriter(self.participant, Topic(self.participant, "rt" + name, kind), qos=reliable)

        self.rgb = writer(topics["rgb"], Image)
        self.depth = writer(topics["depth"], Image)
        self.info = writer(topics["camera_info"], CameraInfo)
        self.regions = writer(topics["regions"], Detection2DArray)
        self.detections = DataReader(
            self.participant,
            Topic(self.participant, "rt" + topics["detections"], Detection2DArray),
            qos=reliable,
        )

    def wait_matched(self, timeout=60.0):
        """Until the node's readers and writer are discovered."""
        end = time.time() + timeout
        ends = [self.rgb, self.depth, self.info, self.regions]
        while time.time() < end:
            if all(w.get_matched_subscriptions() for w in ends) and self.detections.get_matched_publications():
                return
            time.sleep(0.05)
        raise SystemExit("the node was not discovered within %.0f s" % timeout)

    def take(self):
        """The detection arrays that have arrived, with their arrival times."""
        now = time.time()
        return [(now, s) for s in self.detections.take(N=256)]

    def wait_for(self, stamp_s, timeout=60.0):
        """The detection array stamped `stamp_s`, or None within `timeout`; others seen on
        the way are returned too."""
        end = time.time() + timeout
        seen = []
        while time.time() < end:
            for arrived, s in self.take():
                seen.append(s)
                if abs(stamp_seconds(s.header.stamp) - stamp_s) < 1e-9:
                    return s, seen
            time.sleep(0.0005)
        return None, seen


def as_json(array):
    return {
        "stamp": [array.header.stamp.sec, array.header.stamp.nanosec],
        "frame_id": array.header.frame_id,
        "detections": [
            {
                "bbox": [d.bbox.center.position.x, d.bbox.center.position.y, d.bbox.size_x, d.bbox.size_y],
                "id": d.id,
                "stamp": [d.header.stamp.sec, d.header.stamp.nanosec],
                "results": [[r.hypothesis.class_id, r.hypothesis.score] for r in d.results],
            }
            for d in array.detections
        ],
    }


def test(args):
    """The checks of tests/ros2.rs: frames in both encodings, bad messages, a burst."""
    width, height = args["width"], args["height"]
    rgb = open(args["rgb"], "rb").read()
    mm = list(memoryview(open(args["depth"], "rb").read()).cast("H"))
    fx, fy, cx, cy = args["intrinsics"]
    boxes = args["boxes"]
    peer = Peer(args["domain"], args["topics"])
    peer.wait_matched()
    out = {"frames": {}, "burst": []}

    def send(t, colour="rgb8", depth="16UC1", depth_offset=0.0, rgb_bytes=None, frame_boxes=None):
        peer.info.write(camera_info(t, width, height, fx, fy, cx, cy))
        peer.depth.write(depth_image(t + depth_offset, width, height, mm, depth))
        peer.regions.write(regions(t, frame_boxes or boxes, [f"r{i}" for i in range(len(frame_boxes or boxes))]))
        if rgb_bytes is None:
            peer.rgb.write(colour_image(t, width, height, rgb, colour))
        else:
            peer.rgb.write(Image(header(t), height, width, colour, 0, width * 3, rgb_bytes))

    # Two good frames: rgb8 with 16UC1; bgr8 with 32FC1 metres stamped 3 ms off.
    for t, colour, depth, offset in [(1.0, "rgb8", "16UC1", 0.0), (2.0, "bgr8", "32FC1", 0.003)]:
        send(t, colour, depth, offset)
        got, _ = peer.wait_for(t)
        out["frames"][f"{t:.0f}"] = as_json(got) if got else None

    # Bad frames: too few bytes for their size; an encoding the node does not read. Then a
    # good one, which must still be answered, and the bad ones never.
    send(3.0, rgb_bytes=rgb[: len(rgb) // 2])
    send(4.0, colour="mono8", rgb_bytes=rgb[: width * height])
    send(5.0)
    got, seen = peer.wait_for(5.0)
    out["frames"]["5"] = as_json(got) if got else None
    out["bad_answered"] = [as_json(s)["stamp"] for s in seen if s is not got]

    # A burst: frames back to back, far faster than the node infers.
    burst = args["burst"]
    for i in range(burst):
        send(100.0 + i * 0.001)
    quiet_since = time.time()
    end = time.time() + 60
    while time.time() < end and time.time() - quiet_since < 3.0:
        answers = peer.take()
        if answers:
            quiet_since = time.time()
            out["burst"].extend(as_json(s)["stamp"] for _, s in answers)
        time.sleep(0.01)
    json.dump(out, open(args["out"], "w"))


def bench(args):
    """Frames of `width`×`height` with `regions` boxes each, one in flight: each published
    (camera info, depth, regions, colour) after the previous one's detections arrived.
    Writes each round's seconds and each frame's latency from publishing its colour image to
    its detections' arrival."""
    import struct

    width, height, count = args["width"], args["height"], args["regions"]
    rgb = bytes((x * 7 + (i // (width * 3)) * 13) % 256 for i, x in enumerate(range(width * height * 3)))
    mm = [700 + (i % width) // 2 + (i // width) // 3 for i in range(width * height)]
    side = min(width, height) // 3
    boxes = [
        [(k % 4) * (width - side) // 3, (k // 4 % 2) * (height - side), side, side] for k in range(count)
    ]
    peer = Peer(args["domain"], args["topics"])
    peer.wait_matched(timeout=600.0)
    depth = depth_image(0.0, width, height, mm)
    info = camera_info(0.0, width, height, 525.0, 525.0, width / 2, height / 2)
    colour = colour_image(0.0, width, height, rgb)
    t = [1000.0]

    def frame():
        t[0] += 1.0 / 30
        h = header(t[0])
        info.header, depth.header, colour.header = h, h, h
        peer.info.write(info)
        peer.depth.write(depth)
        peer.regions.write(regions(t[0], boxes))
        sent = time.perf_counter()
        peer.rgb.write(colour)
        got, _ = peer.wait_for(t[0], timeout=120.0)
        if got is None or len(got.detections) != count:
            raise SystemExit(f"no detections of {count} regions for frame {t[0]}")
        return time.perf_counter() - sent

    for _ in range(args["warmup"]):
        frame()
    rounds, latencies = [], []
    for _ in range(args["rounds"]):
        start = time.perf_counter()
        latencies += [frame() for _ in range(args["per_round"])]
        rounds.append(time.perf_counter() - start)
    json.dump({"rounds_s": rounds, "latencies_s": latencies}, open(args["out"], "w"))


if __name__ == "__main__":
    args = json.load(open(sys.argv[1]))
    {"test": test, "bench": bench}[args.get("mode", "test")](args)
