"""The onboard controller (firmware/onboard.c), compiled for the host and driven by ctypes.

Checked against the Python core (``controller/core``), which is itself checked against
python-control/scipy in tests/controller/core: the fixed-point C step is bit-identical to the
host's emulation of it (``FixedPointController``), follows the float64 step on the same inputs
within fixed-point precision, closes the loop on the same plant within 1 % of the step,
restarts bumplessly on a design swap, never exceeds the torque limit from a saturated state,
and holds then ramps to release when the host falls silent.
"""

from __future__ import annotations

import ctypes
import dataclasses
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from controller.core.feedback import FeedbackParams, feedback_step, new_feedback_state
from controller.core.imc import DiscreteForceController, discretise_force_controller, imc_step
from controller.design.imc import hand_design
from controller.design.types import DesignError
from controller.devices.serial.onboard import (
    LinkLossParams,
    block_crc,
    block_floats,
    block_nz,
    bumpless_maps,
    check_quantised_stable,
    check_stable,
    fixed_point,
    onboard_block,
    onboard_realisation,
)
from controller.devices.serial.protocol import CTRL_DATA_MAX_FLOATS, OnboardPhase
from controller.plant.true_plant import (
    S_MEAS,
    S_XI,
    new_plant_state,
    new_rng,
    pack_plant_params,
    plant_advance,
    plant_reset,
)
from controller.runtime.bumpless import bumpless_state
from controller.sim.presets import preset
from controller.sim.simulate import simulate

FIRMWARE = Path(__file__).resolve().parents[3] / "firmware"
DT_S = 0.001
RAD_PER_COUNT = 2.0**-20  # a fine encoder, so the same-inputs test compares the arithmetic
STEP_NMM = 150.0  # the paper grasp's largest set-point step (E = 1: alpha = -150 N·mm)


class Onboard:
    """One onboard_state in a Python-owned buffer."""

    def __init__(self, lib: ctypes.CDLL, rad_per_count: float = RAD_PER_COUNT) -> None:
        self.lib = lib
        self.buf = ctypes.create_string_buffer(lib.onboard_shim_size())
        self.now_us = 0
        lib.onboard_init(self.buf, 1000, rad_per_count)

    def load(
        self, block: NDArray[np.float32], nz: int | None = None, *, crc: int | None = None
    ) -> bool:
        """Stage and commit ``block`` (order ``nz``, by default its own)."""
        nz = block_nz(block) if nz is None else nz
        data = np.ascontiguousarray(block, dtype="<f4")
        for off in range(0, data.size, CTRL_DATA_MAX_FLOATS):
            chunk = data[off : off + CTRL_DATA_MAX_FLOATS].tobytes()
            assert self.lib.onboard_stage(self.buf, off, chunk, len(chunk) // 4)
        return bool(self.lib.onboard_commit(self.buf, nz, block_crc(block) if crc is None else crc))

    def step(self, y: float, limit: float = 600.0) -> float:
        """One tick at angle ``y`` (rad, to the encoder's counts); the torque, N·mm."""
        self.now_us += 1000
        counts = round(y / RAD_PER_COUNT)
        return 1e-3 * self.lib.onboard_step(self.buf, self.now_us, counts, round(limit * 1e3), 5)

    @property
    def xi_hat(self) -> float:
        return float(self.lib.onboard_shim_xi_hat(self.buf))

    @property
    def alpha(self) -> float:
        return float(self.lib.onboard_shim_alpha(self.buf))

    @property
    def phase(self) -> OnboardPhase:
        return OnboardPhase(self.lib.onboard_shim_phase(self.buf))

    @property
    def fb_step(self) -> int:
        return int(self.lib.onboard_shim_fb_step(self.buf))


@pytest.fixture(scope="module")
def lib(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ctypes.CDLL]:
    gcc = shutil.which("gcc") or shutil.which("cc")
    assert gcc is not None, "the firmware tests need gcc (Debian: apt-get install gcc)"
    so = tmp_path_factory.mktemp("onboard") / "libonboard.so"
    sources = [
        FIRMWARE / "test" / "onboard_shim.c",
        FIRMWARE / "onboard.c",
        FIRMWARE / "protocol.c",
    ]
    flags = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-fPIC", "-shared"]
    cmd = [gcc, *flags, "-o", str(so), *map(str, sources), "-lm"]
    subprocess.run(cmd, check=True, timeout=120)
    cdll = ctypes.CDLL(str(so))
    f, p, u8, u16, i32 = (
        ctypes.c_float,
        ctypes.c_void_p,
        ctypes.c_uint8,
        ctypes.c_uint16,
        ctypes.c_int32,
    )
    cdll.onboard_shim_size.restype = ctypes.c_size_t
    cdll.onboard_stage.argtypes = [p, u8, ctypes.c_char_p, u8]
    cdll.onboard_stage.restype = ctypes.c_bool
    cdll.onboard_commit.argtypes = [p, u8, u16]
    cdll.onboard_commit.restype = ctypes.c_bool
    cdll.onboard_start.argtypes = [p]
    cdll.onboard_setpoint.argtypes = [p, f]
    cdll.onboard_link_silent.argtypes = [p]
    cdll.onboard_init.argtypes = [p, ctypes.c_uint32, f]
    cdll.onboard_step.argtypes = [p, ctypes.c_uint32, i32, i32, u8]
    cdll.onboard_step.restype = i32
    for name in ("xi_hat", "alpha"):
        getattr(cdll, f"onboard_shim_{name}").argtypes = [p]
        getattr(cdll, f"onboard_shim_{name}").restype = ctypes.c_double
    cdll.onboard_shim_xi_mnmm.argtypes = [p]
    cdll.onboard_shim_xi_mnmm.restype = ctypes.c_long
    cdll.onboard_shim_z.argtypes = [p, ctypes.c_uint]
    cdll.onboard_shim_z.restype = ctypes.c_long
    cdll.onboard_shim_set_z.argtypes = [p, ctypes.c_uint, ctypes.c_long]
    for name in ("fb_step", "phase", "nz", "saturated"):
        getattr(cdll, f"onboard_shim_{name}").argtypes = [p]
        getattr(cdll, f"onboard_shim_{name}").restype = ctypes.c_uint
    yield cdll


@pytest.fixture(scope="module")
def ctrl() -> DiscreteForceController:
    return discretise_force_controller(hand_design(), DT_S)


@pytest.fixture(scope="module")
def hand(ctrl: DiscreteForceController) -> DiscreteForceController:
    """The realisation the hand runs (the block's)."""
    return onboard_realisation(ctrl)


FEEDBACK = FeedbackParams()
LINK = LinkLossParams(hold_s=0.2, ramp_nmm_per_s=400.0, release_nmm=50.0)


def _started(lib: ctypes.CDLL, ctrl: DiscreteForceController) -> Onboard:
    board = Onboard(lib)
    assert board.load(onboard_block(ctrl, FEEDBACK, LINK))
    lib.onboard_start(board.buf)
    return board


def test_block_layout_and_bumpless_maps(
    ctrl: DiscreteForceController, hand: DiscreteForceController
) -> None:
    block = onboard_block(ctrl, FEEDBACK, LINK)
    nz = hand.n_states
    assert nz == block_nz(block) == 3 and block.size == block_floats(nz) == 72
    assert block.dtype == np.float32
    fp = fixed_point(hand)
    np.testing.assert_array_equal(block[1 : 1 + (nz + 3) ** 2], fp.S.ravel().astype(np.float32))
    assert list(block[-7:]) == pytest.approx([200.0, 4.0, 0.03, 50.0, 400.0, 0.2, 1.0], rel=1e-6)
    # The quantised state matrix is the realisation's within fixed-point precision, poles too.
    np.testing.assert_allclose(fp.realised(), hand.Ad, rtol=0, atol=2e-4)
    poles = np.sort(np.abs(np.linalg.eigvals(fp.realised())))
    np.testing.assert_allclose(poles, np.sort(np.abs(np.linalg.eigvals(hand.Ad))), atol=2e-5)
    # The two matrices reproduce the console's bumpless start (a least-squares solve there),
    # in the hand's realisation: the same outputs from the state they give.
    T, P = bumpless_maps(hand)
    rng = np.random.default_rng(7)
    fc = float(ctrl.F_eps[0, 0] * ctrl.C_inv[0, 0])
    for _ in range(5):
        y, xi, u, alpha = rng.normal(size=4) * [0.3, 80.0, 100.0, 120.0]
        want = bumpless_state(hand, np.array([y]), np.array([xi]), np.array([u]), np.array([alpha]))
        v_t = u - fc * y
        a_star, v_star = P @ [xi, v_t, y, alpha]
        np.testing.assert_allclose(T @ [y, a_star, v_star], want, rtol=1e-9, atol=1e-12)
        out = hand.Cd @ want + hand.Dd @ [y, alpha, 0.0]
        np.testing.assert_allclose(out, [xi, v_t], rtol=1e-9, atol=1e-9)


def test_the_hands_realisation_is_the_consoles_controller(
    ctrl: DiscreteForceController, hand: DiscreteForceController
) -> None:
    """Same transfer from [y, alpha, v_a] to [xi_hat, v_cmd], computed independently
    (python-control's forced response of both realisations on random inputs within the
    hand's ranges), in fewer terms: 33 multiply-adds a step become 18."""
    import control

    rng = np.random.default_rng(11)
    n = 4000
    w = np.vstack(
        [rng.uniform(-1.0, 1.0, n), rng.uniform(-200.0, 0.0, n), rng.uniform(-600.0, 600.0, n)]
    )
    t = np.arange(n) * DT_S
    outs = [
        control.forced_response(control.ss(c.Ad, c.Bd, c.Cd, c.Dd, DT_S), t, w).outputs
        for c in (ctrl, hand)
    ]
    scale = np.max(np.abs(outs[0]), axis=1, keepdims=True)
    assert np.max(np.abs(outs[1] - outs[0]) / scale) < 1e-9

    def terms(c: DiscreteForceController) -> int:
        nz = c.n_states
        return int(
            np.count_nonzero(c.Ad - np.eye(nz))
            + np.count_nonzero(c.Bd)
            + np.count_nonzero(c.Cd)
            + np.count_nonzero(c.Dd)
            + 1  # + F x
        )

    assert (ctrl.n_states, hand.n_states) == (5, 3)
    assert (terms(ctrl), terms(hand)) == (33, 18)
    # and the program the hand runs has exactly those terms (fixed point drops none)
    assert int(np.count_nonzero(fixed_point(hand).S)) == 18
    # Re-tuned designs (the page's epsilon and rho) are reduced as well, to the same system.
    for eps, rho in ((0.02, 0.02), (0.05, 0.01), (0.1, 0.05), (0.05, 0.2)):
        c = discretise_force_controller(hand_design(epsilon=eps, rho=rho), DT_S)
        r = onboard_realisation(c)
        assert r.n_states == 3 and terms(r) <= 19, (eps, rho, terms(r))
        y = [
            control.forced_response(control.ss(k.Ad, k.Bd, k.Cd, k.Dd, DT_S), t, w).outputs
            for k in (c, r)
        ]
        assert np.max(np.abs(y[1] - y[0]) / np.max(np.abs(y[0]), axis=1, keepdims=True)) < 1e-6


def test_unstable_or_oversized_design_is_never_packed(ctrl: DiscreteForceController) -> None:
    unstable = DiscreteForceController(
        **{**ctrl.__dict__, "Ad": ctrl.Ad + np.eye(ctrl.n_states) * 0.02}
    )
    with pytest.raises(DesignError, match="unstable"):
        onboard_block(unstable, FEEDBACK, LINK)
    big = DiscreteForceController(
        **{**ctrl.__dict__, "Ad": np.zeros((7, 7)), "Bd": np.zeros((7, 3)), "Cd": np.zeros((2, 7))}
    )
    with pytest.raises(ValueError, match="order <= 6"):
        onboard_block(big, FEEDBACK, LINK)
    # The check runs on the quantised realisation: a state increment that rounds to zero is
    # a pole at exactly 1 (the float design is stable), refused.
    check_stable(ctrl)
    fp = fixed_point(onboard_realisation(ctrl))
    check_quantised_stable(fp)
    S = fp.S.copy()
    i = int(np.flatnonzero(fp.S[3:, :3].diagonal())[0])
    S[3 + i, i] = 0.0  # a state's own decay (Ad[i, i] - 1) quantised away
    with pytest.raises(DesignError, match="quantised spectral radius"):
        check_quantised_stable(dataclasses.replace(fp, S=S))


def test_commit_refuses_a_bad_block(lib: ctypes.CDLL, ctrl: DiscreteForceController) -> None:
    block = onboard_block(ctrl, FEEDBACK, LINK)
    nz = block_nz(block)
    board = Onboard(lib)
    assert not board.load(block, nz, crc=block_crc(block) ^ 1)  # one bit off
    assert not board.load(block, 7)  # beyond ONBOARD_NZ_MAX
    bad = block.copy()
    bad[3] = np.float32(np.inf)
    assert not board.load(bad, nz)
    bad = block.copy()
    bad[-7] = 0.0  # feedback full scale must be > 0
    assert not board.load(bad, nz)
    bad = block.copy()
    bad[1] = np.float32(1.0 / 3.0)  # not an exact m 2^-e coefficient
    assert not board.load(bad, nz)
    bad = block.copy()
    bad[-8] = 0.5  # a row shift must be an integer
    assert not board.load(bad, nz)
    assert not lib.onboard_stage(board.buf, 250, bytes(8), 2)  # past the largest block
    # Nothing was installed: no torque, whatever the angle.
    lib.onboard_start(board.buf)
    lib.onboard_setpoint(board.buf, -100.0)
    assert board.step(0.4) == 0.0 and lib.onboard_shim_nz(board.buf) == 0
    assert board.load(block, nz)
    board.step(0.0)
    assert lib.onboard_shim_nz(board.buf) == nz


def _paper_grasp(duration_s: float = 4.0) -> dict[str, NDArray[np.float64]]:
    sc = preset("paper-grasp").model_copy(update={"duration_s": duration_s})
    return simulate(sc).columns


def test_c_step_follows_the_python_step_on_the_same_inputs(
    lib: ctypes.CDLL, ctrl: DiscreteForceController, hand: DiscreteForceController
) -> None:
    cols = _paper_grasp()
    board = _started(lib, ctrl)
    arrays, z = ctrl.arrays(), ctrl.initial_state()
    fp, z_fp = fixed_point(hand), [0] * hand.n_states
    err_u = err_xi = 0.0
    for y_exact, alpha in zip(cols["theta_rad"], cols["alpha_nmm"], strict=True):
        y = round(y_exact / RAD_PER_COUNT) * RAD_PER_COUNT  # the angle the C step is given
        lib.onboard_setpoint(board.buf, alpha)
        u_c = board.step(y)
        u_py, xi_py = imc_step(arrays, z, y, alpha, 600.0)
        err_u = max(err_u, abs(u_c - u_py))
        err_xi = max(err_xi, abs(board.xi_hat - xi_py))
        # The host's emulation of the fixed-point arithmetic is exact (bit for bit).
        u_fp, xi_fp = fp.step(z_fp, fp.y_units(y), round(alpha * 1000), 600_000)
        assert (u_fp, xi_fp) == (round(u_c * 1000), round(board.xi_hat * 1000))
        assert [
            lib.onboard_shim_z(board.buf, i) for i in range(lib.onboard_shim_nz(board.buf))
        ] == z_fp
    # Fixed point: each coefficient keeps a 15-bit mantissa (3e-5 relative) and the step's
    # terms reach ~2000 N·mm (D_Q y), so ~0.07 N·mm of torque and ~0.02 N·mm of xi_hat
    # (measured 0.067 and 0.021) is the arithmetic; 1e-3 of the step is the bar.
    print(f"C step vs float64 step: |du| <= {err_u:.4f}, |dxi_hat| <= {err_xi:.4f} N.mm")
    assert err_u < 1e-3 * STEP_NMM, err_u
    assert err_xi < 1e-3 * STEP_NMM, err_xi
    assert np.max(np.abs(cols["xi_hat_nmm"])) > 100.0  # the grasp did squeeze


def test_y_from_the_hands_encoder_count_in_integers(
    lib: ctypes.CDLL, ctrl: DiscreteForceController, hand: DiscreteForceController
) -> None:
    """The hand's own encoder (2 pi / 32768 rad a count, y_per_count = 25 735.9...): y is
    round(counts q / 2^16) with q = y_per_count rounded to 2^-16 (four 16 x 16 products on
    the hand, no float), saturated beyond the count that reaches 2^30; the whole step then is
    the host's emulation's, bit for bit, whatever the count's sign or size."""
    rad_per_count = 2.0 * np.pi / 32768
    board = Onboard(lib, rad_per_count)
    assert board.load(onboard_block(ctrl, FEEDBACK, LINK))
    lib.onboard_start(board.buf)
    lib.onboard_setpoint(board.buf, -120.0)
    y_per_count = np.float32(2.0**27) * np.float32(rad_per_count)  # as the hand's float32
    q = round(float(y_per_count) * 65536.0)
    c_max = int(np.float32(2.0**30) / y_per_count)
    fp, z = fixed_point(hand), [0] * hand.n_states
    rng = np.random.default_rng(7)
    counts_seq = [0, *rng.integers(-60_000, 60_000, 300), c_max, c_max + 1, -c_max - 1]
    for counts in (int(c) for c in counts_seq):
        board.now_us += 1000
        u = lib.onboard_step(board.buf, board.now_us, counts, 600_000, 5)
        # (the first step, at counts 0, starts from the zero state: onboard_start)
        if abs(counts) <= c_max:
            y = (counts * q + 2**15) >> 16
        else:
            y = 2**30 if counts > 0 else -(2**30)
        u_fp, xi_fp = fp.step(z, y, -120_000, 600_000)
        assert (u, lib.onboard_shim_xi_mnmm(board.buf)) == (u_fp, xi_fp), counts
        assert [
            lib.onboard_shim_z(board.buf, i) for i in range(lib.onboard_shim_nz(board.buf))
        ] == z
    assert lib.onboard_shim_saturated(board.buf) == 1  # the last count was beyond the bound


def test_c_controller_closes_the_loop_like_the_python_simulator(
    lib: ctypes.CDLL, ctrl: DiscreteForceController
) -> None:
    sc = preset("paper-grasp").model_copy(update={"duration_s": 4.0})
    ref = simulate(sc).columns
    params = sc.plant_params()
    plant_p = pack_plant_params(params)
    plant_s = new_plant_state(params)
    rng = new_rng(sc.seed)
    plant_reset(plant_p, plant_s, rng, 0.0)
    board = _started(lib, ctrl)
    xi_true = np.empty(sc.n_samples)
    xi_hat = np.empty(sc.n_samples)
    for i, alpha in enumerate(ref["alpha_nmm"]):
        lib.onboard_setpoint(board.buf, alpha)
        xi_true[i] = plant_s[S_XI]
        u = board.step(plant_s[S_MEAS], float(params.torque_limit_nmm))
        xi_hat[i] = board.xi_hat
        plant_advance(plant_p, plant_s, rng, u, DT_S)
    assert np.max(np.abs(xi_true - ref["xi_true_nmm"])) < 0.01 * STEP_NMM
    assert np.max(np.abs(xi_hat - ref["xi_hat_nmm"])) < 0.01 * STEP_NMM


def test_c_feedback_steps_match_python(lib: ctypes.CDLL, ctrl: DiscreteForceController) -> None:
    board = _started(lib, ctrl)
    board.step(0.0)  # the committed design is swapped in at a tick
    p, s = FEEDBACK.pack(), new_feedback_state()
    # Only the feedback map of the design is used: drive it through onboard_feedback.
    design = ctypes.c_void_p(ctypes.addressof(board.buf) + _LIVE_OFFSET)
    lib.onboard_feedback.argtypes = [
        ctypes.c_void_p,
        ctypes.c_uint8,
        ctypes.c_int32,
        ctypes.c_uint8,
    ]
    lib.onboard_feedback.restype = ctypes.c_uint8
    k_c = 0
    sweep = np.concatenate([np.linspace(0, 260, 400), np.linspace(260, -30, 400)])
    for xi in sweep:
        _, k_py = feedback_step(p, s, float(xi))
        k_c = lib.onboard_feedback(design, k_c, round(float(xi) * 1000), 3)
        assert k_c == min(k_py, 3), xi


_LIVE_OFFSET = 0  # onboard_state starts with the live design


def test_design_swap_is_bumpless(lib: ctypes.CDLL, ctrl: DiscreteForceController) -> None:
    cols = _paper_grasp(2.5)
    board = _started(lib, ctrl)
    for y, alpha in zip(cols["theta_rad"], cols["alpha_nmm"], strict=True):
        lib.onboard_setpoint(board.buf, alpha)
        u_before = board.step(y)
    xi_before = board.xi_hat
    faster = discretise_force_controller(hand_design(rho=0.01), DT_S)
    assert board.load(onboard_block(faster, FEEDBACK, LINK))
    u_after = board.step(float(cols["theta_rad"][-1]))
    # The estimate and the torque continue across the swap (the plant has not moved).
    assert abs(board.xi_hat - xi_before) < 0.5
    assert abs(u_after - u_before) < 0.5
    assert abs(u_before) > 50.0


def test_link_loss_holds_then_ramps_to_release(
    lib: ctypes.CDLL, ctrl: DiscreteForceController
) -> None:
    board = _started(lib, ctrl)
    lib.onboard_setpoint(board.buf, -150.0)
    for _ in range(10):
        board.step(0.4)
    lib.onboard_link_silent(board.buf)
    phases = []
    alphas = []
    for _ in range(1000):
        board.step(0.4)
        phases.append(board.phase)
        alphas.append(board.alpha)
    hold_ticks = phases.index(OnboardPhase.RAMP)
    assert hold_ticks == pytest.approx(LINK.hold_s / DT_S, abs=1)
    assert all(a == -150.0 for a in alphas[: hold_ticks - 1])
    ramp = np.diff(alphas[hold_ticks : hold_ticks + 100])
    np.testing.assert_allclose(ramp, LINK.ramp_nmm_per_s * DT_S, rtol=1e-3)
    off = phases.index(OnboardPhase.OFF)
    assert (off - hold_ticks) * DT_S == pytest.approx(200.0 / LINK.ramp_nmm_per_s, abs=2e-3)
    assert alphas[-1] == LINK.release_nmm
    # A set point from the host after a hold ends it.
    lib.onboard_setpoint(board.buf, -120.0)
    assert board.phase is OnboardPhase.OFF  # OFF waits for ENABLE (hand_logic restarts it)
    board2 = _started(lib, ctrl)
    lib.onboard_link_silent(board2.buf)
    board2.step(0.1)
    assert board2.phase is OnboardPhase.HOLD
    lib.onboard_setpoint(board2.buf, -120.0)
    board2.step(0.1)
    assert board2.phase is OnboardPhase.TRACK and board2.alpha == -120.0


def test_a_saturated_state_never_drives_beyond_the_limit(
    lib: ctypes.CDLL, ctrl: DiscreteForceController
) -> None:
    board = _started(lib, ctrl)
    lib.onboard_setpoint(board.buf, -100.0)
    for _ in range(50):
        board.step(0.3, limit=200.0)
    rng = np.random.default_rng(3)
    z_max = 2**29
    for trial in range(300):
        # any state at all: saturated, wrapped by a bug, random int32
        z = rng.choice([z_max, -z_max, 2**31 - 1, -(2**31)], size=lib.onboard_shim_nz(board.buf))
        if trial % 2:
            z = rng.integers(-(2**31), 2**31, size=lib.onboard_shim_nz(board.buf))
        for i, v in enumerate(z):
            lib.onboard_shim_set_z(board.buf, i, int(v))
        y = float(rng.uniform(-2000.0, 2000.0))  # beyond y's own saturation too
        u = board.step(y, limit=200.0)
        assert abs(u) <= 200.0, (z, y, u)
        assert all(
            abs(lib.onboard_shim_z(board.buf, i)) <= z_max
            for i in range(lib.onboard_shim_nz(board.buf))
        )
    assert lib.onboard_shim_saturated(board.buf) in (0, 1)
    # and the hand's own bound holds with the limit at zero (disabled): no torque at all
    assert board.step(0.5, limit=0.0) == 0.0
