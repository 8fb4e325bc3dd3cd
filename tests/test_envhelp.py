"""Every environment variable the packages read is explained by the CLIs' --help."""

import re
from pathlib import Path

from pmcore.envhelp import ENV_VARS, environment_help

ROOT = Path(__file__).resolve().parents[1]
# a project variable's name as a string literal: read in place (`os.environ.get("PM_...")`) or
# through a constant (`ENV = "PMJAX_COMPILE_CACHE"`)
NAMED = re.compile(r"""["']((?:PM|PMJAX)_[A-Z_]+)["']""")


def _read_by_the_code() -> set[str]:
    names = set()
    for pkg in ("pmcore", "pmbench", "pmjax", "pmtorch", "parity"):
        for path in (ROOT / pkg).rglob("*.py"):
            names |= set(NAMED.findall(path.read_text()))
    return names


def test_every_variable_read_is_in_the_help():
    from parity.cli import build_parser as parity_parser
    from pmjax.cli import build_parser as pmjax_parser
    from pmtorch.cli import build_parser as pmtorch_parser

    read = _read_by_the_code()
    assert {"PM_MALLOC_TUNE", "PM_DEBUG"} <= read                        # the scan works
    assert read <= set(ENV_VARS), f"undocumented: {sorted(read - set(ENV_VARS))}"
    helps = {"pmtorch": pmtorch_parser().format_help(), "parity": parity_parser().format_help(),
             "pmjax": pmjax_parser().format_help()}
    for name in read:
        assert any(f"  {name}=" in h for h in helps.values()), name
    assert "PM_MALLOC_TUNE=0" in helps["pmjax"] and "PM_MALLOC_TUNE" not in helps["pmtorch"]
    assert "PMJAX_COMPILE_CACHE" in read                                  # named through a constant
    for name in ("PMJAX_COMPILE_CACHE=DIR", "JAX_COORDINATOR_ADDRESS=HOST:PORT"):
        assert f"  {name}" in helps["pmjax"], name
    # the text is wrapped, indented under its name, not lost
    text = environment_help("PM_MALLOC_TUNE", width=40)
    assert text.splitlines()[1] == "  PM_MALLOC_TUNE=0"
    body = " ".join(line.strip() for line in text.splitlines()[2:])
    assert body == ENV_VARS["PM_MALLOC_TUNE"][1]
    assert max(len(line) for line in text.splitlines()[2:]) <= 40
