import subprocess
import sys


def test_core_imports_no_io_modules():
    code = (
        "import sys, gfmav.core.design, gfmav.core.graph, gfmav.core.formation, "
        "gfmav.core.potential, gfmav.core.observers, gfmav.core.law, gfmav.core.dynamics, "
        "gfmav.core.stack\n"
        "bad = [m for m in ('pymavlink', 'zenoh', 'asyncio', 'mavsdk') if m in sys.modules]\n"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"gfmav.core imported {out.stdout.strip()}"
