"""The STM32F407 reference port compiles and links into a checked firmware image.

`make -C firmware_bridge stm32-check` builds ecp210_fw.elf/.bin/.map with arm-none-eabi-gcc (here
into a temporary BUILD directory) and runs board/stm32f4/check_image.py on it. A copy of that image
whose tick vector points at Default_Handler must be rejected by the same checker.
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest

FW = Path(__file__).resolve().parents[1] / "firmware_bridge"
CHECKER = FW / "board" / "stm32f4" / "check_image.py"
PREFIX = "arm-none-eabi-"
TICK_VECTOR_WORD = 16 + 54  # TIM6_DAC_IRQn, after the SP and the 15 exception vectors

# .ci/run installs the tools and sets ECP_RT_REQUIRE_TARGET_TOOLS=1: there a missing tool fails
# these tests (with make's install hint) instead of skipping them.
REQUIRED = os.environ.get("ECP_RT_REQUIRE_TARGET_TOOLS") == "1"
pytestmark = pytest.mark.skipif(
    shutil.which(PREFIX + "gcc") is None and not REQUIRED,
    reason="arm-none-eabi-gcc not on PATH (apt-get install gcc-arm-none-eabi "
    "libnewlib-arm-none-eabi)",
)
PASSED_RE = re.compile(r"^ecpfw: (\d+) passed, (\d+) failed$", re.M)


def run(*cmd: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, check=False)


@pytest.fixture(scope="module")
def image(tmp_path_factory: pytest.TempPathFactory) -> Path:
    build = tmp_path_factory.mktemp("fw_build")
    result = run("make", "-C", str(FW), f"BUILD={build}", "stm32-check")
    assert result.returncode == 0, result.stdout + result.stderr
    checks = [line for line in result.stdout.splitlines() if line.startswith(("PASS", "FAIL"))]
    assert checks and all(line.startswith("PASS") for line in checks), result.stdout
    for topic in ("vector table", "reset vector", "IRQ 54", "allocation-free", "flash", "RAM"):
        assert any(topic in line for line in checks), (topic, result.stdout)
    return build / "stm32f4"


def test_stm32_image_builds_and_passes_checks(image: Path) -> None:
    for name in ("ecp210_fw.elf", "ecp210_fw.bin", "ecp210_fw.map"):
        assert (image / name).stat().st_size > 0, name


def test_checker_rejects_tick_vector_on_default_handler(image: Path, tmp_path: Path) -> None:
    elf = image / "ecp210_fw.elf"
    vectors = tmp_path / "vectors.bin"
    extract = run(
        f"{PREFIX}objcopy", "-O", "binary", "--only-section=.isr_vector", str(elf), str(vectors)
    )
    assert extract.returncode == 0, extract.stderr
    nm = run(f"{PREFIX}nm", str(elf)).stdout.splitlines()
    default = int(next(line.split()[0] for line in nm if line.endswith(" Default_Handler")), 16)
    table = bytearray(vectors.read_bytes())
    struct.pack_into("<I", table, 4 * TICK_VECTOR_WORD, default | 1)
    vectors.write_bytes(bytes(table))
    broken = tmp_path / "broken.elf"
    patch = run(
        f"{PREFIX}objcopy", f"--update-section=.isr_vector={vectors}", str(elf), str(broken)
    )
    assert patch.returncode == 0, patch.stderr

    result = run(sys.executable, str(CHECKER), str(broken))
    assert result.returncode == 1, result.stdout
    failed = [line for line in result.stdout.splitlines() if line.startswith("FAIL")]
    assert len(failed) == 1 and "TIM6_DAC_IRQHandler" in failed[0], result.stdout


@pytest.mark.skipif(
    shutil.which("qemu-system-arm") is None and not REQUIRED,
    reason="qemu-system-arm not on PATH (apt-get install qemu-system-arm)",
)
def test_core_unit_tests_pass_on_an_emulated_cortex_m4(tmp_path: Path) -> None:
    """The same unit tests as `make test`, built with the image's core objects, on QEMU's
    mps2-an386."""
    target = run("make", "-C", str(FW), f"BUILD={tmp_path}", "test-cm4")
    assert target.returncode == 0, target.stdout + target.stderr
    host = run("make", "-C", str(FW), f"BUILD={tmp_path / 'host'}", "test")
    assert host.returncode == 0, host.stdout + host.stderr
    (t_pass, t_fail), (h_pass, h_fail) = (
        map(int, PASSED_RE.findall(r.stdout)[-1]) for r in (target, host)
    )
    # every host test also ran, and passed, on the target
    assert t_fail == h_fail == 0 and t_pass == h_pass > 0


# 10 % of a 1 ms period at 168 MHz, even at 2 cycles per instruction
TICK_BUDGET_INSTRUCTIONS = 8400


@pytest.mark.skipif(
    shutil.which("qemu-system-arm") is None and not REQUIRED,
    reason="qemu-system-arm not on PATH (apt-get install qemu-system-arm)",
)
def test_board_tick_fits_its_instruction_budget_on_the_cortex_m4(tmp_path: Path) -> None:
    """`make bench-cm4` counts instructions per tick (QEMU -icount: deterministic, not a timing)."""
    result = run("make", "-C", str(FW), f"BUILD={tmp_path}", "bench-cm4")
    assert result.returncode == 0, result.stdout + result.stderr
    m = re.search(r"median ([\d.]+) instructions per tick", result.stdout)
    assert m is not None, result.stdout
    assert 100 < float(m.group(1)) < TICK_BUDGET_INSTRUCTIONS, result.stdout
