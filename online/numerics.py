"""The CPU bf16 numerics guard: is bf16 autocast right on *this* CPU, for *this* preset?

oneDNN picks its convolution kernels per CPU class (AMX, AVX-512 with or without bf16, AVX2;
``ONEDNN_MAX_CPU_ISA`` caps the choice), and a kernel can be wrong on one class only. Seen with
torch 2.13.0 (its bundled oneDNN) on the ``AVX512_CORE`` and ``AVX512_CORE_BF16`` kernels (an
AMD EPYC Zen 4, and an AMX Xeon capped to those ISAs), not on AMX nor AVX2: the **bf16 weight
gradient of a dilated 3×3 convolution on NHWC (channels_last) input, with a channel count that
is not a multiple of 16** (20, 24, 40; 8, 12, 16, 32, 48, 64 are right) is garbage — NaN, or
finite values of 1e33 — and the training step that reads it crashed with a segmentation
fault. The same convolution on NCHW input is right. The refinement stages' dilated blocks
(24 and 16 channels, dilations 2, 4, 8) hit it.

So, before the first training step of a process (``online.trainer.Trainer``):

1. :func:`dilated_nhwc_bf16_ok` — a micro-probe of that one convolution (a few ms). Where it
   is wrong, the dilated convolutions run on NCHW input (``_DilatedBlock.nchw``): right on
   every ISA, ~25 % slower per step on AMX, which is why it is not the default.
2. :func:`check_bf16_step` — one bf16 step of the actual preset on a small fixed input, against
   the same step in float32: the loss and every gradient finite, all gradients within
   ``GRAD_TOL`` and each within ``GRAD_TOL_PARAM`` (relative L2), the disparity within
   ``DISP_TOL_PX``; then both steps timed on a larger ``SPEED_SIZE`` triplet: bf16 must pay
   (≤ ``SPEED_BAR`` × float32's CPU time; on CPUs without bf16 instructions it is emulated and
   never does, so it is not even run).
   It fails → the trainer runs float32, with one log line that says why and how to force
   either (``train.cpu_bf16: true | false | auto``).

Both results are cached per CPU model + flags, ISA caps, torch version, thread count and preset
(``<cache>/numerics-<key>.json``, the native kernels' cache folder), so a machine pays the check
(1–3 s of CPU) once. aarch64 runs the same checks: oneDNN (or the reference kernels) without AMX.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import platform
import threading
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

log = logging.getLogger("rigd.online.numerics")

# bf16 keeps 8 mantissa bits: a conv's gradient is off by ~0.5 % from float32's, and the noise
# adds up through the feature extractor. Measured on the small preset (shipped weights, the check
# input, AMX and AVX-512 with the workaround): all gradients together off by 6.5 % (relative L2),
# the worst parameter (a BatchNorm bias, a sum that nearly cancels) by 32 %, the disparity by
# ≤ 0.13 px. A broken kernel is off by orders of magnitude (NaN, 1e33), so the bars sit well
# above the noise and far below that.
GRAD_TOL = 0.25  # all gradients together, relative L2
GRAD_TOL_PARAM = 1.0  # any one parameter, relative L2 (floored at GRAD_FLOOR of the largest norm)
# A parameter whose float32 gradient is under this share of the largest parameter gradient is
# judged by its error against that floor, not against its own norm. At 1e-3, the default
# weights of 2026-12-20 (step 11500) failed the check on AMX: the feature extractor's convs,
# at 1.3-4.5e-3 of the largest norm on the check's 48×96 triplet, came out 1.2-2.7 off
# (bf16 rounding noise through the cost volume), while the whole gradient was within 1.5 %,
# the disparity within 0.05 px, and that very net had trained 4500 bf16 steps, none skipped.
# The kernel faults the check is for give NaN or ~1e33 (caught at any floor).
GRAD_FLOOR = 1e-2
DISP_TOL_PX = 0.5
# bf16 is kept only where it is right *and* pays: its step at most this share of float32's,
# timed on a SPEED_SIZE triplet. Not the check's 48×96: there fixed per-call costs weigh as
# much as the kernels, and on a real AVX-512 + bf16 CPU without AMX (AMD EPYC Zen 5, one
# thread) its ratio was 0.86–0.93 — on either side of the bar from one run to the next — where
# the 256×512 fine-tune step's was 0.73; at 96×192 0.67, at 128×256 0.64. (An AMX Xeon: 0.65
# at 48×96 vs 0.64; capped to AVX512_CORE_BF16 1.16 vs 1.26, that class's bf16 kernels being
# slower than float32's on the Xeon: both sides of the bar at any size.)
SPEED_BAR = 0.9
SPEED_REPEAT = 3
CHECK_SIZE = (48, 96)  # (H, W) of the fixed input: small, so the check costs well under 2 s
SPEED_SIZE = (96, 192)  # (H, W) the two steps are timed at: ~1.3 s of CPU on that Zen 5
CHECK_SHIFT_PX = 4
# The probe's convolution: the channel count and dilation of the kernel seen broken.
PROBE_CHANNELS = 24
PROBE_DILATION = 2

# Part of the cache key: a change to what the check decides on makes every machine check anew.
CHECK_VERSION = 4  # 3: GRAD_FLOOR 1e-3 → 1e-2; the key has the check's weights; 4: SPEED_SIZE
ENV_VARS = ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY", "ONEDNN_DEFAULT_FPMATH_MODE")


@dataclass(frozen=True)
class Bf16Plan:
    """What the guard decided for this CPU. bf16: train with bf16 autocast (else float32);
    nchw_dilated: run the dilated convolutions on NCHW input; reason: one line, why;
    worst_param / worst_rel: the parameter whose bf16 gradient was furthest from float32's
    (relative L2); disp_err_px: max |bf16 − fp32| of the disparity; seconds: the check's cost;
    cached: read from the cache file; bf16_s, fp32_s: CPU seconds of the check's step in each
    precision (min of SPEED_REPEAT, alternating)."""

    bf16: bool
    nchw_dilated: bool
    reason: str
    worst_param: str = ""
    worst_rel: float = 0.0
    disp_err_px: float = 0.0
    seconds: float = 0.0
    cached: bool = False
    bf16_s: float = 0.0
    fp32_s: float = 0.0


def _cpuinfo(*keys: str) -> str | None:
    """The value of the first ``/proc/cpuinfo`` line that starts with one of ``keys`` (None
    where there is no such line or no such file)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(keys):
                return line.split(":", 1)[1].strip()
    return None


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    return _cpuinfo("model name", "Model", "Hardware") or platform.processor() \
        or platform.machine()


def onednn_isa() -> str:
    """The ISA oneDNN dispatches (``torch.backends.mkldnn``'s verbose line is not exposed, so
    the CPU's flags capped by ``ONEDNN_MAX_CPU_ISA``): AMX, AVX512_CORE_BF16, AVX512_CORE,
    AVX2, or the machine name where oneDNN has no x86 kernels."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return platform.machine()
    flags = set((_cpuinfo("flags") or "").split())
    order = ["AVX2", "AVX512_CORE", "AVX512_CORE_BF16", "AVX512_CORE_AMX"]
    need = {"AVX2": {"avx2"}, "AVX512_CORE": {"avx512f", "avx512bw", "avx512vl", "avx512dq"},
            "AVX512_CORE_BF16": {"avx512_bf16"}, "AVX512_CORE_AMX": {"amx_bf16", "amx_tile"}}
    best = "SSE41"
    for isa in order:
        if not need[isa] <= flags:
            break
        best = isa
    cap = (os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or "").upper()
    if cap in order and best in order and order.index(cap) < order.index(best):
        best = cap
    return best


def cache_key(preset) -> str:
    """What the decision depends on: the check itself (CHECK_VERSION), and what the kernels
    oneDNN picks depend on: CPU model and flags, the ISA caps, torch and its oneDNN, torch's
    thread count, and the preset's layers; and the weights the check runs (check_net: new
    default weights are a new check)."""
    from online.checkpoint import DEFAULT_WEIGHTS
    from online.native import _cpu_key

    try:
        st = Path(DEFAULT_WEIGHTS).stat()
        weights = f"{st.st_size}:{st.st_mtime_ns}"
    except OSError:
        weights = "none"
    parts = [f"check {CHECK_VERSION}", _cpu_key(), torch.__version__, str(torch.backends.mkldnn.is_available()),
             str(torch.get_num_threads()), repr(preset), weights,
             *(f"{k}={os.environ.get(k, '')}" for k in ENV_VARS)]
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()[:16]


# -- the probe ----------------------------------------------------------------------------------


def dilated_nhwc_bf16_ok() -> bool:
    """Whether the bf16 weight gradient of a dilated 3×3 conv on NHWC input agrees with float32
    (the kernel seen broken; module docstring). A few ms."""
    g = torch.Generator().manual_seed(0)
    conv = nn.Conv2d(PROBE_CHANNELS, PROBE_CHANNELS, 3, padding=PROBE_DILATION,
                     dilation=PROBE_DILATION)
    x = torch.randn(2, PROBE_CHANNELS, 16, 32, generator=g)
    grads = []
    for bf16 in (True, False):
        conv.zero_grad(set_to_none=True)
        xi = x.contiguous(memory_format=torch.channels_last) if bf16 else x
        with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
            y = conv(xi)
        y.float().square().mean().backward()
        grads.append(conv.weight.grad.float())
    return _rel_err(grads[0], grads[1]) < GRAD_TOL


def set_nchw_dilated(net: nn.Module, on: bool) -> int:
    """Set every dilated block of ``net``'s refinement (and guided) stages to take NCHW input
    (``on``) or the stage's channels_last layout. Returns the number of blocks set."""
    from online.refine import _DilatedBlock

    n = 0
    for m in net.modules():
        if isinstance(m, _DilatedBlock) and m.a.dilation[0] > 1:
            m.nchw = on
            n += 1
    return n


# -- the step check -----------------------------------------------------------------------------


def _rel_err(a: Tensor, b: Tensor) -> float:
    """‖a − b‖ / ‖b‖ (inf where a is not finite)."""
    if not torch.isfinite(a).all():
        return float("inf")
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


def check_images(size: tuple[int, int] = CHECK_SIZE) -> dict[str, Tensor]:
    """A fixed textured triplet (1, 3, H, W) in [0, 1]: smooth noise seen CHECK_SHIFT_PX apart
    (center → right shift −d, center → left +d), the same on every machine."""
    h, w = size
    d = CHECK_SHIFT_PX
    g = torch.Generator().manual_seed(1234)
    base = torch.rand(1, 3, h // 4 + 1, (w + 4 * d) // 4 + 1, generator=g)
    base = F.interpolate(base, (h, w + 4 * d), mode="bilinear", align_corners=False)
    base = base + 0.15 * torch.rand(1, 3, h, w + 4 * d, generator=g)
    base = (base - base.min()) / (base.max() - base.min())
    o = 2 * d
    return {"center": base[..., o:o + w], "right": base[..., o + d:o + d + w],
            "left": base[..., o - d:o - d + w]}


def _grads(net: nn.Module, images: dict[str, Tensor], bf16: bool):
    from online.multiscopic import LossConfig, multiscopic_loss
    from online.network import match_many

    net.zero_grad(set_to_none=True)
    sides = {v: images[v] for v in ("right", "left")}
    scales = {v: torch.ones(1) for v in sides}
    with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
        out = match_many(net, images["center"], sides)
    total = multiscopic_loss(images, out, scales, LossConfig())["total"]
    total.backward()
    grads = {n: p.grad.detach().float().clone() for n, p in net.named_parameters()
             if p.grad is not None}
    return float(total.detach()), out["right"][0].detach().float(), grads


def check_net(preset) -> nn.Module:
    """The net the check runs: ``preset`` with the shipped weights where they fit it (a trained
    net; a randomly initialised one is chaotic — its soft-argmin over a random cost volume
    moves by pixels under bf16 rounding alone), else seeded weights. Every zero-initialised
    weight (the stages' heads) gets small values, so that every layer gets a gradient."""
    from online.checkpoint import DEFAULT_WEIGHTS, read_checkpoint
    from online.network import MultiscopicNet

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        net = MultiscopicNet(preset)
        with contextlib.suppress(Exception):  # noqa: BLE001 — other presets: seeded weights
            net.load_state_dict(read_checkpoint(DEFAULT_WEIGHTS)["trainer"]["model"])
        with torch.no_grad():
            for p in net.parameters():
                if p.ndim > 1 and not p.any():
                    p.normal_(0.0, 0.01)
    return net


def worst_parameter(g_b: dict[str, Tensor], g_f: dict[str, Tensor]) -> tuple[str, float]:
    """(name, relative L2 error) of the parameter whose bf16 gradient ``g_b`` is furthest from
    float32's ``g_f`` (name → gradient; names missing from ``g_b`` are skipped); inf for a
    non-finite one. A gradient under GRAD_FLOOR of the largest float32 norm is judged against
    that floor: a relative error of a near-zero gradient is noise."""
    scale = max(float(g.norm()) for g in g_f.values())
    worst, worst_rel = "", 0.0
    for name, gf in g_f.items():
        gb = g_b.get(name)
        if gb is None:
            continue
        if not torch.isfinite(gb).all():
            return name, float("inf")
        rel = float((gb - gf).norm() / max(float(gf.norm()), GRAD_FLOOR * scale, 1e-12))
        if rel > worst_rel:
            worst, worst_rel = name, rel
    return worst, worst_rel


def check_bf16_step(preset, nchw_dilated: bool = False,
                    size: tuple[int, int] = CHECK_SIZE) -> Bf16Plan:
    """One training forward + backward of ``preset`` (:func:`check_net`) on
    :func:`check_images`, in bf16 autocast and in float32. Passes when the bf16 loss and
    gradients are finite, every parameter's gradient is within GRAD_TOL of float32's (relative
    L2) and the disparity within DISP_TOL_PX."""
    t0 = time.perf_counter()
    net = check_net(preset)
    net.train()
    set_nchw_dilated(net, nchw_dilated)
    images = check_images(size)
    loss_b, disp_b, g_b = _grads(net, images, bf16=True)
    loss_f, disp_f, g_f = _grads(net, images, bf16=False)
    if not (torch.isfinite(torch.tensor(loss_b)) and torch.isfinite(disp_b).all()):
        return Bf16Plan(False, nchw_dilated, f"the bf16 loss is {loss_b} (float32 {loss_f:.4g})",
                        seconds=time.perf_counter() - t0)
    worst, worst_rel = worst_parameter(g_b, g_f)
    names = [n for n in g_f if n in g_b]
    overall = _rel_err(torch.cat([g_b[n].flatten() for n in names]),
                       torch.cat([g_f[n].flatten() for n in names]))
    disp_err = float((disp_b - disp_f).abs().max())
    ok = overall <= GRAD_TOL and worst_rel <= GRAD_TOL_PARAM and disp_err <= DISP_TOL_PX
    bf16_s = fp32_s = 0.0
    if ok:
        agrees = (f"the bf16 step agrees with float32 (gradients off by {overall:.1%}, the "
                  f"worst, {worst}, by {worst_rel:.1%}; disparity by {disp_err:.2f} px)")
        bf16_s, fp32_s = time_steps(net, check_images(SPEED_SIZE))
        ok = bf16_s <= SPEED_BAR * fp32_s
        reason = (f"{agrees} and {'pays' if ok else 'does not pay'}: step {bf16_s:.3f} s CPU "
                  f"vs float32 {fp32_s:.3f} s ({bf16_s / fp32_s:.2f}×, bar {SPEED_BAR})")
    else:
        reason = (f"the bf16 step disagrees with float32: gradients off by {overall:.3g} (bar "
                  f"{GRAD_TOL}), {worst} by {worst_rel:.3g} (bar {GRAD_TOL_PARAM}), disparity "
                  f"by {disp_err:.3g} px (bar {DISP_TOL_PX})")
    return Bf16Plan(ok, nchw_dilated, reason, worst, worst_rel, disp_err,
                    time.perf_counter() - t0, bf16_s=bf16_s, fp32_s=fp32_s)


def time_steps(net: nn.Module, images: dict[str, Tensor]) -> tuple[float, float]:
    """CPU seconds (process time: steadier than wall time on a shared CPU) of one forward +
    backward of ``net`` on ``images`` in bf16 and in float32, min of SPEED_REPEAT alternating
    calls."""
    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(SPEED_REPEAT):
        for bf16 in (True, False):
            c0 = time.process_time()
            _grads(net, images, bf16)
            times[bf16].append(time.process_time() - c0)
    return min(times[True]), min(times[False])


# -- the cached plan ----------------------------------------------------------------------------

_plans: dict[str, Bf16Plan] = {}
_lock = threading.Lock()


def _cache_file(key: str) -> Path:
    from online.native import cache_dir

    return cache_dir() / f"numerics-{key}.json"


def _read_cached(key: str) -> Bf16Plan | None:
    with contextlib.suppress(OSError, ValueError, TypeError):
        d = json.loads(_cache_file(key).read_text())
        names = {f.name for f in fields(Bf16Plan)}
        return Bf16Plan(**({k: v for k, v in d.items() if k in names} | {"cached": True}))
    return None


def _write_cached(key: str, plan: Bf16Plan) -> None:
    path = _cache_file(key)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(asdict(plan) | {"cpu": cpu_model(), "isa": onednn_isa(),
                                                   "torch": torch.__version__}))
        os.replace(tmp, path)
    except OSError as e:  # a read-only cache costs the check once per process, nothing more
        log.debug("numerics cache %s not written: %s", path, e)


def cpu_bf16_plan(preset, check: bool = True) -> Bf16Plan:
    """The guard's decision for ``preset`` on this CPU (cached; module docstring). check False
    (``train.cpu_bf16: true``): the probe only, bf16 forced."""
    from online.network import get_preset

    preset = get_preset(preset)
    key = cache_key(preset) + ("" if check else "-forced")
    with _lock:
        if key in _plans:
            return _plans[key]
        plan = _read_cached(key)
        if plan is None:
            t0 = time.perf_counter()
            # a plan asked for from inside a prediction (no_grad / inference_mode) still needs
            # the backward it checks
            with torch.inference_mode(False), torch.enable_grad():
                plan = _make_plan(preset, check)
            plan = Bf16Plan(**(asdict(plan) | {"seconds": time.perf_counter() - t0}))
            _write_cached(key, plan)
        _plans[key] = plan
        return plan


def native_bf16() -> bool:
    """Whether this CPU has bf16 instructions oneDNN uses: AVX512_BF16 or AMX on x86 (as
    capped by ``ONEDNN_MAX_CPU_ISA``), the BF16 extension on aarch64 (``bf16`` in
    /proc/cpuinfo's Features: Neoverse V1/V2, not the Cortex-A76 of a Raspberry Pi 5 nor the
    A78AE of a Jetson Orin). Elsewhere oneDNN emulates bf16, slower than float32."""
    isa = onednn_isa()
    if isa in ("AVX512_CORE_BF16", "AVX512_CORE_AMX"):
        return True
    if isa in ("aarch64", "arm64"):
        return "bf16" in (_cpuinfo("Features") or "").split()
    return False


def _make_plan(preset, check: bool) -> Bf16Plan:
    with torch.random.fork_rng(devices=[]):  # the probe's layer init leaves the caller's RNG
        nchw = not dilated_nhwc_bf16_ok()
    if check and not native_bf16():
        return Bf16Plan(False, nchw, f"this CPU has no bf16 instructions (oneDNN ISA "
                                     f"{onednn_isa()}): emulated bf16 is slower than float32")
    if check:
        return check_bf16_step(preset, nchw_dilated=nchw)
    return Bf16Plan(True, nchw, "train.cpu_bf16: true (the step check skipped)")


def clear_cache() -> None:
    """Forget the in-process plans (tests; the files stay)."""
    with _lock:
        _plans.clear()
