"""Reading scenario files from disk (the only file I/O under the formation core).

A scenario is a TOML file, or the bare name of one shipped with the package
(``paper_2d_square``: the repository's ``configs/``, installed as ``bpe_mav.configs``),
so ``bpe-mav run paper_2d_square`` works from any directory.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from bpe_mav.errors import ConfigError
from bpe_mav.formation.scenario import Scenario, parse_scenario


def shipped_scenarios() -> dict[str, Path]:
    """Name -> file of every scenario shipped with the package."""
    try:
        root = resources.files("bpe_mav.configs")
    except ModuleNotFoundError:
        return {}
    return {Path(str(f)).stem: Path(str(f)) for f in sorted(root.iterdir(), key=lambda f: f.name) if f.name.endswith(".toml")}


def scenario_path(path: str | Path) -> Path:
    """The file a scenario argument means: the path itself, or a shipped scenario's name."""
    p = Path(path)
    if not p.exists() and p.suffix == "" and p.name == str(path):
        shipped = shipped_scenarios()
        if p.name in shipped:
            return shipped[p.name]
    return p


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file (or a shipped one by name); ConfigError names
    the file and key."""
    p = scenario_path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        names = ", ".join(shipped_scenarios())
        raise ConfigError(f"{p}: no such scenario file" + (f" (shipped scenarios: {names})" if names and p.suffix == "" else "")) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from None
    return parse_scenario(text, str(p))
