"""The viser scene: page served and port freed, poses from theta, object squeeze and colour,
the feeder thread; viser on a browser-blocked port with its share URL refused, and the 3D
view's gate (``server.view.gate``) started and stopped around it."""

from __future__ import annotations

import errno
import math
import socket
import threading
import time
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
import viser
from scipy.spatial.transform import Rotation

from bench._serve import free_port
from server.security.hosts import HostPolicy
from server.security.tickets import ViewTickets
from server.view.feeder import SceneFeeder
from server.view.gate import ViewGate, ViewGateApp, client_message_allowed
from server.view.kinematics import HandGeometry
from server.view.scene import HandScene
from server.view.viser_server import BROWSER_BLOCKED_PORTS, ScenePortInUseError
from tests.viser_wire import CAMERA

pytestmark = pytest.mark.timeout(60)

CONTACT_RAD = 0.8


def can_bind(port: int) -> bool:
    """Whether a server could listen on ``port`` now (SO_REUSEADDR, as asyncio/uvicorn do)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            s.listen()
        except OSError:
            return False
        return True


@pytest.fixture(scope="module")
def scene() -> Iterator[HandScene]:
    hand_scene = HandScene("127.0.0.1", 0)
    hand_scene.start()
    yield hand_scene
    hand_scene.stop()


def sample(theta_rad: float, grip_nmm: float = 0.0) -> dict[str, float]:
    return {
        "t_s": 1.0,
        "emg": 0.5,
        "alpha_nmm": -125.0,
        "xi_hat_nmm": -grip_nmm,
        "xi_true_nmm": -grip_nmm,
        "theta_rad": theta_rad,
        "torque_nmm": 10.0,
        "feedback_level": 1.0,
    }


def rotation(wxyz: np.ndarray) -> Rotation:
    w, x, y, z = (float(v) for v in wxyz)
    return Rotation.from_quat([x, y, z, w])


def scale3(handle: viser.IcosphereHandle) -> tuple[float, float, float]:
    scale = handle.scale
    assert isinstance(scale, tuple) and len(scale) == 3
    return (float(scale[0]), float(scale[1]), float(scale[2]))


def pad_points_world(hand_scene: HandScene) -> list[np.ndarray]:
    """Each finger's pad (inner face of the distal phalanx, at its middle) in world
    coordinates, composed from the node transforms read back from viser."""
    geo = hand_scene.geometry
    points = []
    for base, chain in zip(hand_scene.finger_bases, hand_scene.joints, strict=True):
        rot = rotation(base.wxyz)
        pos = np.asarray(base.position, dtype=float)
        for joint in chain:
            pos = pos + rot.apply(joint.position)
            rot = rot * rotation(joint.wxyz)
        # In the distal frame the phalanx runs along +z and -x faces the hand's axis.
        local_pad = np.array([-geo.phalanx_width_m / 2, 0.0, geo.phalanx_lengths_m[2] / 2])
        points.append(pos + rot.apply(local_pad))
    return points


def test_page_is_served_while_running_and_port_is_freed_after_stop() -> None:
    port = free_port()
    hand_scene = HandScene("127.0.0.1", port)
    assert not hand_scene.running
    with hand_scene:
        hand_scene.start()  # idempotent
        assert hand_scene.running and hand_scene.port == port
        response = httpx.get(f"http://127.0.0.1:{port}/", timeout=10.0)
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/html")
        assert "<html" in response.text.lower()
        # The operator page embeds this one in an iframe from another port.
        assert "x-frame-options" not in response.headers
        assert "content-security-policy" not in response.headers
        assert not can_bind(port)
    assert not hand_scene.running
    hand_scene.stop()  # idempotent
    assert can_bind(port)
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"http://127.0.0.1:{port}/", timeout=2.0)


def test_by_default_viser_takes_a_free_browser_blocked_port_on_loopback() -> None:
    first, second = HandScene(), HandScene()
    with first, second:
        assert first.host == "127.0.0.1"
        assert first.port in BROWSER_BLOCKED_PORTS and second.port in BROWSER_BLOCKED_PORTS
        assert first.port != second.port  # the first one taken: the next free one
        assert httpx.get(f"http://127.0.0.1:{second.port}/", timeout=10).status_code == 200
        ports = (first.port, second.port)
    assert all(can_bind(p) for p in ports if p is not None)


def test_the_share_url_is_refused_even_when_asked_over_the_wire(scene: HandScene) -> None:
    import msgspec
    from websockets.sync.client import connect

    server = scene.server
    assert server is not None
    before = scene.share_url_refusals
    assert server.request_share_url() is None
    server.disconnect_share_url()
    assert scene.share_url_refusals == before + 2
    # What viser's handlers do with a client's ShareUrlRequest: the instance's method, now the
    # refusal (no tunnel to share.viser.studio is ever opened).
    with connect(
        f"ws://127.0.0.1:{scene.port}/",
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        compression=None,
        max_size=None,
    ) as ws:
        ws.send(msgspec.msgpack.encode({"type": "ShareUrlRequest"}))
        deadline = time.monotonic() + 10
        while scene.share_url_refusals < before + 3:
            assert time.monotonic() < deadline
            time.sleep(0.02)


def test_the_gate_serves_the_view_and_frees_its_port_at_stop(scene: HandScene) -> None:
    from websockets.sync.client import connect

    assert scene.port is not None
    port = free_port()
    hosts = HostPolicy.build(bind_host="127.0.0.1", ports=(8000, port))
    app = ViewGateApp(
        upstream_port=scene.port,
        hosts=hosts,
        frame_ancestors=hosts.origins_for_port(8000),
        token_required=lambda: False,
        tickets=ViewTickets(),
    )
    gate = ViewGate(app, "127.0.0.1", port)
    threads = set(threading.enumerate())
    gate.start()
    gate.start()  # idempotent
    try:
        assert gate.running and not can_bind(port)
        page = httpx.get(f"http://127.0.0.1:{port}/", timeout=10)
        assert page.status_code == 200 and "<title>Viser</title>" in page.text
        assert "frame-ancestors http://127.0.0.1:8000" in page.headers["content-security-policy"]
        assert httpx.get(f"http://127.0.0.1:{port}/", headers={"Host": "evil"}).status_code == 421
        # A viewer stays connected through stop(): the gate closes it and still frees the port.
        ws = connect(
            f"ws://127.0.0.1:{port}/",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            compression=None,
            max_size=None,
        )
        assert ws.recv(timeout=10)
    finally:
        started = time.monotonic()
        gate.stop()
        stop_s = time.monotonic() - started
    gate.stop()  # idempotent
    assert not gate.running and can_bind(port) and stop_s < 5.0
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"http://127.0.0.1:{port}/", timeout=2.0)
    ws.close()
    deadline = time.monotonic() + 5
    while {t for t in threading.enumerate() if t.name == "myohand-view-gate"} - threads:
        assert time.monotonic() < deadline
        time.sleep(0.05)


def test_the_gate_lets_camera_poses_through_and_nothing_else() -> None:
    import msgspec

    camera = dict(CAMERA)
    assert client_message_allowed(msgspec.msgpack.encode(camera)) is None
    refused = {
        "GuiUpdateMessage": {"type": "GuiUpdateMessage", "uuid": "x", "updates": {"value": 1}},
        "ShareUrlRequest": {"type": "ShareUrlRequest"},
        "ShareUrlDisconnect": {"type": "ShareUrlDisconnect"},
        "FileTransferPart": {"type": "FileTransferPart"},
        "GetRenderResponseMessage": {"type": "GetRenderResponseMessage"},
        "malformed ViewerCameraMessage": {**camera, "fov": "wide"},
    }
    for why, message in refused.items():
        assert client_message_allowed(msgspec.msgpack.encode(message)) == why
    assert client_message_allowed(msgspec.msgpack.encode({**camera, "extra": 1})) is not None
    assert client_message_allowed(b"\xc1") == "malformed"
    assert client_message_allowed(msgspec.msgpack.encode([1, 2])) == "malformed"


def test_a_taken_port_raises_a_clear_oserror() -> None:
    with socket.socket() as blocker:
        blocker.bind(("127.0.0.1", 0))
        blocker.listen()
        port = blocker.getsockname()[1]
        hand_scene = HandScene("127.0.0.1", port)
        with pytest.raises(ScenePortInUseError) as info:
            hand_scene.start()
        assert isinstance(info.value, OSError)
        assert info.value.errno == errno.EADDRINUSE
        assert str(port) in str(info.value)
        assert not hand_scene.running


def test_construction_validates_and_opens_nothing() -> None:
    with pytest.raises(ValueError, match="port"):
        HandScene(port=70000)
    assert HandScene().port is None  # a browser-blocked port, chosen at start
    with pytest.raises(ValueError, match="full_scale_grip_nmm"):
        HandScene(full_scale_grip_nmm=0.0)
    with pytest.raises(ValueError, match="flex_gain"):
        HandGeometry(flex_gain=-1.0)
    with pytest.raises(ValueError, match="phalanx_lengths_m"):
        HandGeometry(phalanx_lengths_m=(0.03, 0.02))  # type: ignore[arg-type]
    idle = HandScene("127.0.0.1", free_port())
    assert idle.update(sample(1.0), object_kind="sponge", contact_rad=CONTACT_RAD) is False
    assert idle.stats() == {"running": False, "port": idle.port, "clients": 0}


def test_pads_close_monotonically_towards_the_axis_without_crossing() -> None:
    geo = HandGeometry()
    radii = [geo.pad_rz_m(t)[0] for t in np.linspace(0.0, geo.theta_max_rad, 81)]
    assert np.all(np.diff(radii) < 0.0)
    assert 0.0 < radii[-1] < 0.01  # fingertips nearly meet at the stop, but do not cross
    assert radii[0] > 0.06  # splayed open


def test_update_poses_the_joints_with_the_tendon_coupling(scene: HandScene) -> None:
    scene.update(sample(0.0), object_kind="sponge", contact_rad=CONTACT_RAD)
    before = [[joint.wxyz.copy() for joint in chain] for chain in scene.joints]
    theta = 1.2
    scene.update(sample(theta), object_kind="sponge", contact_rad=CONTACT_RAD)
    assert len(scene.joints) == 3
    for chain, old in zip(scene.joints, before, strict=True):
        angles = []
        for joint, old_wxyz in zip(chain, old, strict=True):
            assert not np.allclose(joint.wxyz, old_wxyz)
            rotvec = rotation(joint.wxyz).as_rotvec()
            # Flexion is a rotation about the finger's local -y (curling towards the axis).
            assert rotvec[0] == pytest.approx(0.0, abs=1e-12)
            assert rotvec[2] == pytest.approx(0.0, abs=1e-12)
            angles.append(-rotvec[1])
        # q = q_open + theta * 1.34 * (0.45, 0.35, 0.20), q_open = (-0.6, 0, 0).
        expected = (-0.6 + theta * 1.34 * 0.45, theta * 1.34 * 0.35, theta * 1.34 * 0.20)
        assert angles == pytest.approx(expected, abs=1e-9)
    # Beyond the stop the pose saturates; NaN leaves it as it was.
    scene.update(sample(5.0), object_kind="sponge", contact_rad=CONTACT_RAD)
    at_stop = [joint.wxyz.copy() for joint in scene.joints[0]]
    scene.update(sample(1.6), object_kind="sponge", contact_rad=CONTACT_RAD)
    assert all(np.allclose(j.wxyz, w) for j, w in zip(scene.joints[0], at_stop, strict=True))
    scene.update(sample(math.nan), object_kind="sponge", contact_rad=CONTACT_RAD)
    assert all(np.allclose(j.wxyz, w) for j, w in zip(scene.joints[0], at_stop, strict=True))


def test_pads_touch_the_object_at_contact_and_squeeze_it_beyond(scene: HandScene) -> None:
    sponge = scene.objects["sponge"]
    scene.update(sample(CONTACT_RAD), object_kind="sponge", contact_rad=CONTACT_RAD)
    sx, sy, sz = scale3(sponge)
    assert sx == pytest.approx(sz) and sy == pytest.approx(sz)  # uncompressed ball
    centre = np.asarray(sponge.position)
    for pad in pad_points_world(scene):
        # Radius of the ball (unit icosphere scaled) equals the pad's distance from the axis.
        assert math.hypot(pad[0], pad[1]) == pytest.approx(sx, rel=1e-9)
        assert pad[2] == pytest.approx(centre[2], rel=1e-9)

    squeezes = []
    for theta in (1.0, 1.2, 1.4):
        scene.update(sample(theta, 50.0), object_kind="sponge", contact_rad=CONTACT_RAD)
        sx, sy, sz = scale3(sponge)
        assert sx == pytest.approx(sy)
        # Still touching: the compressed radius is where the pads are now.
        pad_r = [math.hypot(p[0], p[1]) for p in pad_points_world(scene)]
        assert pad_r == pytest.approx([sx] * 3, rel=1e-9)
        squeezes.append(sx / sz)
    assert 1.0 > squeezes[0] > squeezes[1] > squeezes[2] > 0.05
    # Below contact the object is not compressed.
    scene.update(sample(0.3, 0.0), object_kind="sponge", contact_rad=CONTACT_RAD)
    assert scale3(sponge)[0] == pytest.approx(scale3(sponge)[2])


def test_object_colour_follows_grip_and_kind_selects_the_node(scene: HandScene) -> None:
    sponge, rigid = scene.objects["sponge"], scene.objects["rigid"]
    colours = []
    for grip in (0.0, 50.0, 100.0, 200.0, 400.0):
        scene.update(sample(1.0, grip), object_kind="sponge", contact_rad=CONTACT_RAD)
        colours.append(tuple(int(c) for c in sponge.color))
    assert colours[0] == (40, 90, 255)  # blue at no grip
    assert colours[3] == (235, 40, 30)  # red at full scale (200 N·mm)
    assert colours[4] == colours[3]  # clipped beyond full scale
    reds = [c[0] for c in colours[:4]]
    blues = [c[2] for c in colours[:4]]
    assert reds == sorted(reds) and len(set(reds)) == 4
    assert blues == sorted(blues, reverse=True) and len(set(blues)) == 4
    # Half scale is halfway: 40 + 0.5 * (235 - 40) = 137.5 -> 138 (rounded).
    assert colours[2] == (138, 65, 142)
    # A pulling (positive) estimate is not a grip.
    scene.update(sample(1.0, -30.0), object_kind="sponge", contact_rad=CONTACT_RAD)
    assert tuple(sponge.color) == (40, 90, 255)

    assert sponge.visible and not rigid.visible
    scene.update(sample(1.0, 10.0), object_kind="rigid", contact_rad=0.9)
    assert rigid.visible and not sponge.visible
    scene.update(sample(1.0), object_kind="none", contact_rad=0.9)
    assert not rigid.visible and not sponge.visible
    with pytest.raises(ValueError, match="object_kind"):
        scene.update(sample(1.0), object_kind="jelly", contact_rad=0.9)


def test_feeder_updates_from_its_own_thread_and_stops(scene: HandScene) -> None:
    threads: set[str] = set()
    theta = [0.0]

    def latest() -> dict[str, float]:
        threads.add(threading.current_thread().name)
        theta[0] = (theta[0] + 0.01) % 1.6
        return sample(theta[0], 80.0)

    feeder = SceneFeeder(scene, latest, lambda: ("sponge", CONTACT_RAD), rate_hz=40.0)
    feeder.start()
    feeder.start()  # idempotent
    deadline = time.monotonic() + 10.0
    time.sleep(1.0)
    while feeder.updates < 40 and time.monotonic() < deadline:
        time.sleep(0.05)
    stats = feeder.stats()
    feeder.stop()
    assert not feeder.running
    assert feeder.updates >= 40
    assert threads == {"myohand-scene-feeder"}
    assert stats["port"] == scene.port and stats["clients"] == 0
    assert isinstance(stats["update_hz"], float) and stats["update_hz"] >= 20.0
    assert stats["errors"] == 0
    count = feeder.updates
    time.sleep(0.2)
    assert feeder.updates == count  # stopped means stopped
    feeder.stop()  # idempotent


def test_feeder_skips_missing_samples_and_survives_errors(scene: HandScene) -> None:
    calls = [0]

    def latest() -> dict[str, float] | None:
        calls[0] += 1
        return None if calls[0] < 5 else sample(1.0)

    def object_info() -> tuple[str, float]:
        if calls[0] < 10:
            raise RuntimeError("object selection unavailable")
        return ("rigid", CONTACT_RAD)

    feeder = SceneFeeder(scene, latest, object_info, rate_hz=100.0)
    feeder.start()
    deadline = time.monotonic() + 10.0
    while feeder.updates < 5 and time.monotonic() < deadline:
        time.sleep(0.02)
    feeder.stop()
    assert feeder.updates >= 5
    assert feeder.stats()["errors"] == 5  # calls 5..9 raised; 1..4 had no sample
    assert feeder.updates == calls[0] - 9


def test_feeder_reads_the_telemetry_ring(scene: HandScene) -> None:
    from controller.runtime.telemetry import TelemetryRing
    from controller.sim.samples import SAMPLE_COLUMNS

    ring = TelemetryRing(SAMPLE_COLUMNS, 64)
    feeder = SceneFeeder(scene, ring.latest, lambda: ("sponge", CONTACT_RAD), rate_hz=50.0)
    feeder.start()
    try:
        time.sleep(0.1)
        assert feeder.updates == 0  # nothing published yet
        row = sample(1.2, 100.0)
        ring.append(np.array([row[name] for name in SAMPLE_COLUMNS]))
        deadline = time.monotonic() + 10.0
        while feeder.updates < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        feeder.stop()
    assert feeder.updates >= 3 and feeder.stats()["errors"] == 0
    middle = scene.joints[1][1]
    assert -rotation(middle.wxyz).as_rotvec()[1] == pytest.approx(1.2 * 1.34 * 0.35)
    assert tuple(scene.objects["sponge"].color) == (138, 65, 142)  # 100 of 200 N·mm
