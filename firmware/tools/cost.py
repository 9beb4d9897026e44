"""``make cost``: each ported filter's cost per update on the Cortex-M4F, from its instruction
count under QEMU.

The bench image (``BENCH=1``) runs both filters over 3000 samples of the TN2-XYZ profile at
100 Hz and times each update with the SysTick (the core clock, 168 MHz). QEMU runs with
``-icount shift=0``: every guest instruction advances emulated time by 1 ns, so SysTick ticks
count instructions (instructions = ticks · 10⁹ / 168·10⁶). Cycles come from a CPI model of the
M4F: 1.0 (every instruction single-cycle, the ART accelerator hiding the flash's wait states)
to 1.6 (loads 2 cycles, taken branches 2–4, VDIV/VSQRT 14, flash stalls on misses); the
printed table gives the time at 168 MHz for both ends, against the thesis's 8.5 ms per 10 ms.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time

CORE_HZ = 168e6
CPI = (1.0, 1.6)
THESIS_MS = 8.5


def run(elf: str, timeout_s: float = 300.0) -> dict[str, dict[str, int]]:
    argv = ["qemu-system-arm", "-M", "netduinoplus2", "-nographic", "-monitor", "none",
            "-serial", "stdio", "-icount", "shift=0", "-kernel", elf]
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    out: dict[str, dict[str, int]] = {}
    deadline = time.monotonic() + timeout_s
    try:
        for line in proc.stdout:
            if line.strip() == "bench done":
                break
            m = re.match(r"bench (\w+) (.*)", line.strip())
            if m:
                fields = m.group(2).split()
                out[m.group(1)] = {k: int(v) for k, v in zip(fields[::2], fields[1::2],
                                                               strict=False)}
            if time.monotonic() > deadline:
                break
    finally:
        proc.kill()
        proc.wait()
    return out


def main(argv: list[str]) -> int:
    res = run(argv[0])
    ticks_per_insn = CORE_HZ / 1e9  # shift=0: 1 instruction = 1 ns
    print(f"per update on the STM32F405 (Cortex-M4F, {CORE_HZ / 1e6:.0f} MHz), instructions "
          "counted by QEMU -icount shift=0; time for CPI 1.0 … 1.6")
    print(f"{'filter':<14} {'instructions':>13} {'max':>9} {'time µs':>15} "
          f"{'% of 10 ms':>12} {'vs thesis 8.5 ms':>17}")
    for name, r in res.items():
        if name == "clock":
            continue
        mean = r["mean_ticks"] / ticks_per_insn
        peak = r["max_ticks"] / ticks_per_insn
        lo, hi = (mean * c / CORE_HZ * 1e6 for c in CPI)
        print(f"{name:<14} {mean:13.0f} {peak:9.0f} {lo:7.0f} … {hi:5.0f} "
              f"{hi / 100:10.2f} % {THESIS_MS * 1e3 / hi:12.0f}× less")
    return 0 if len(res) >= 3 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
