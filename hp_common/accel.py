"""Which device and precision a learner trains in: `--device auto|cpu|cuda`, `--precision auto|fp32|bf16`.

Shared by the worker's learner and the planner's trainer (which never import each other). torch is imported
inside the functions, so the rest of hp_common stays importable without it.

bf16 means autocast: the matmuls run in bfloat16, while the master weights, the optimiser state, the losses, the
TD targets and the normalisers stay float32. On a CPU it pays only where the hardware multiplies bf16 natively
(AVX512-BF16 or AMX): elsewhere oneDNN emulates it and it is slower than fp32, so `auto` picks fp32 there and an
explicit `bf16` is refused (docs/hardware.md, figures in docs/results.md).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path

CPUINFO = Path("/proc/cpuinfo")
# /proc/cpuinfo flags of native bf16 matmuls: AVX512-BF16 (AMD Zen 4+, Intel Cooper Lake / Sapphire Rapids+) and AMX.
BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")


class Precision(str, enum.Enum):
    AUTO = "auto"  # bf16 where the device multiplies it natively (CPU: AVX512-BF16 or AMX), else fp32
    FP32 = "fp32"
    BF16 = "bf16"


class Device(str, enum.Enum):
    AUTO = "auto"  # cuda where torch sees a GPU, else cpu
    CPU = "cpu"
    CUDA = "cuda"


class UnsupportedCompute(ValueError):
    """A --device or --precision this machine cannot run (or cannot run faster than the alternative)."""


@dataclass(frozen=True)
class Compute:
    """What a learner was resolved to: the torch device, fp32 or bf16, and why (for the log)."""

    device: str  # "cpu", "cuda", "cuda:1"
    precision: str  # "fp32" or "bf16"
    reason: str

    @property
    def device_type(self) -> str:
        return self.device.split(":")[0]

    @property
    def bf16(self) -> bool:
        return self.precision == "bf16"

    def autocast(self):
        """The context the learner's forward passes run in: bf16 autocast, or a disabled one (fp32)."""
        import torch

        return torch.autocast(self.device_type, dtype=torch.bfloat16, enabled=self.bf16)

    def describe(self) -> str:
        return f"device {self.device}, precision {self.precision} ({self.reason})"


def cpu_flags(cpuinfo: Path | None = None) -> set[str]:
    """The first processor's flags in /proc/cpuinfo; empty where there is no such file (not Linux)."""
    try:
        text = (cpuinfo or CPUINFO).read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            return set(line.split(":", 1)[1].split())
    return set()


def cpu_native_bf16() -> tuple[bool, str]:
    """Whether this CPU multiplies bf16 natively, and what said so. torch's own checks (the ones its oneDNN
    kernels dispatch on) come first; /proc/cpuinfo is the fallback where a torch build lacks them. oneDNN's
    `_is_mkldnn_bf16_supported` is not used: it is true on any AVX512 CPU, emulation included."""
    import torch

    if not torch.backends.mkldnn.is_available():
        return False, "this torch build has no oneDNN (mkldnn), which runs CPU bf16 matmuls"
    checks = [
        (name, getattr(torch.cpu, name, None)) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    ]
    if any(fn is not None for _, fn in checks):
        found = [name.removeprefix("_is_").removesuffix("_supported") for name, fn in checks if fn is not None and fn()]
        if found:
            return True, f"CPU has {' and '.join(found)} (torch.cpu)"
        return False, "CPU has neither avx512_bf16 nor amx (torch.cpu)"
    flags = cpu_flags() & set(BF16_CPU_FLAGS)
    if flags:
        return True, f"CPU has {' and '.join(sorted(flags))} (/proc/cpuinfo)"
    return False, "CPU has neither avx512_bf16 nor amx_bf16 (/proc/cpuinfo)"


def resolve_device(requested: Device | str) -> str:
    import torch

    requested = Device(requested)
    if requested is Device.CUDA and not torch.cuda.is_available():
        raise UnsupportedCompute(
            "--device cuda: torch sees no CUDA GPU here (a CPU-only torch build, no driver, or "
            "CUDA_VISIBLE_DEVICES hides it); use --device cpu or auto"
        )
    if requested is Device.AUTO:
        return "cuda" if torch.cuda.is_available() else "cpu"
    return requested.value


def resolve_compute(
    device: Device | str, precision: Precision | str, device_index: int | None = None, auto_bf16: str | None = None
) -> Compute:
    """The device and precision a learner trains in. `auto` precision is bf16 on a CPU that multiplies it
    natively and fp32 elsewhere, a GPU included (bf16 on a GPU is measured nowhere yet: ask for it explicitly).
    `auto_bf16`: why auto keeps fp32 even there (a learner whose bf16 step measured no faster), or None.
    Raises UnsupportedCompute for a GPU that is not there, or bf16 on a CPU that would only emulate it."""
    import torch

    dev = resolve_device(device)
    if dev == "cuda" and device_index is not None and torch.cuda.device_count() > 0:
        dev = f"cuda:{device_index % torch.cuda.device_count()}"
    precision = Precision(precision)
    if dev.startswith("cuda"):
        if precision is Precision.BF16:
            if not torch.cuda.is_bf16_supported():
                raise UnsupportedCompute(
                    f"--precision bf16: {torch.cuda.get_device_name(dev)} has no bf16 support; "
                    f"use --precision fp32 or auto"
                )
            return Compute(dev, "bf16", "asked for")
        return Compute(
            dev,
            "fp32",
            "asked for"
            if precision is Precision.FP32
            else "auto: bf16 on a GPU is not measured yet, so auto keeps fp32",
        )
    native, why = cpu_native_bf16()
    if precision is Precision.BF16:
        if not native:
            raise UnsupportedCompute(
                f"--precision bf16: {why}, so bf16 would be emulated, which is slower than fp32; "
                f"use --precision fp32 or auto (auto picks fp32 here)"
            )
        return Compute(dev, "bf16", f"asked for; {why}")
    if precision is Precision.FP32:
        return Compute(dev, "fp32", "asked for")
    if native and auto_bf16 is not None:
        return Compute(dev, "fp32", f"auto: {why}, but {auto_bf16}")
    return Compute(dev, "bf16" if native else "fp32", f"auto: {why}")


def distributed_backend(device: str) -> str:
    """torch.distributed backend of a group whose gradients live on `device`: gloo on CPU; on a GPU, NCCL for
    the CUDA tensors (the gradients) and gloo for the CPU ones (normaliser sums, the state handed to a joiner)."""
    return "cpu:gloo,cuda:nccl" if device.startswith("cuda") else "gloo"
