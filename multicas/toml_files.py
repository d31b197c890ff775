"""Reading the TOML files users write (campuses, operator pools): built-in by name, or from disk."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from multicas.campus_limits import MAX_FILE_BYTES
from multicas.errors import ConfigError


def read_toml(
    name_or_path: str | Path, *, package: str, folder: tuple[str, ...], builtins: tuple[str, ...], what: str
) -> tuple[dict[str, Any], str]:
    """Read a built-in TOML file (by name, from ``package``'s data ``folder``) or a TOML file on disk.

    Returns the parsed document and its source name for error messages (``file: key: reason``).

    Raises:
        ConfigError: for an unknown name, an unreadable file or invalid TOML (naming the line).
    """
    if isinstance(name_or_path, str) and name_or_path in builtins:
        source = f"{name_or_path}.toml"
        text = resources.files(package).joinpath(*folder, source).read_text(encoding="utf-8")
    else:
        path = Path(name_or_path)
        source = str(path)
        if not path.is_file():
            plural = what + ("es" if what.endswith("s") else "s")
            raise ConfigError(f"{source}: no such {what} file (built-in {plural}: {', '.join(builtins)})")
        try:
            if path.stat().st_size > MAX_FILE_BYTES:
                raise ConfigError(f"{source}: larger than {MAX_FILE_BYTES} bytes")
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise ConfigError(f"{source}: cannot read: {err}") from err
    try:
        return tomllib.loads(text), source
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: {err}") from err
    except RecursionError as err:  # arrays nested thousands deep
        raise ConfigError(f"{source}: nested too deeply") from err
