import subprocess
import sys


def test_the_serving_path_imports_no_torch():
    """ARCHITECTURE.md invariant 1: `echotrack serve` runs from the base install, where torch is absent."""
    code = (
        "import sys\n"
        "import service.app, echotrack.engine, echotrack.demo, clients.client, echotrack.cli, echotrack.cli.demo\n"
        "import clients.cli, echotrack.wire\n"
        "parser = echotrack.cli.build_parser()\n"
        "bad = sorted(m for m in ('torch', 'transformers', 'scipy') if m in sys.modules)\n"
        "assert not bad, bad\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
