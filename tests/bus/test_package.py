import subprocess
import sys

import gfmav.bus


def test_every_name_in_all_exists():
    for name in gfmav.bus.__all__:
        assert hasattr(gfmav.bus, name), name


def test_import_does_no_work():
    code = (
        "import threading; before = threading.active_count(); import gfmav.bus; "
        "assert threading.active_count() == before, 'a thread started at import'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_package_docstring_documents_keys_and_layout():
    doc = gfmav.bus.__doc__
    for text in ("gfmav/<mission>/<agent>/state", "/telemetry", "/presence", "/ready"):
        assert text in doc
    assert 'magic ``b"GF"``' in doc and "27+n+8p" in doc
