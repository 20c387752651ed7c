"""Reading scenario files from disk (the only file I/O under the formation core)."""

from __future__ import annotations

from pathlib import Path

from bpe_mav.errors import ConfigError
from bpe_mav.formation.scenario import Scenario, parse_scenario


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file; ConfigError names the file and key."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from None
    return parse_scenario(text, str(p))
