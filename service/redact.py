"""Keep server paths out of what clients see: problem details and job error messages.

Readers word their errors with the path they opened (`/srv/data/tmp/form-x/part-y/scan.laz:
not a LAS file`), which tells a client where the deployment keeps its files. `scrub_paths`
rewrites such text: a path the caller knows becomes the client's own file name, any other
absolute path becomes its last component.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Mapping
from pathlib import Path

# A path-like token: optional leading / or ./ or ../, then at least one "component/".
_PATH_TOKEN = re.compile(
    r"(?<![\w.:/~@-])(?:/|\.{1,2}/)?(?:[^\s/'\"`,;:()\[\]{}<>|]+/)+[^\s/'\"`,;:()\[\]{}<>|]*"
)


def _known_forms(path: str | Path) -> list[str]:
    forms = {str(path)}
    with contextlib.suppress(OSError, RuntimeError):
        forms.add(str(Path(path).resolve()))
    return sorted(forms, key=len, reverse=True)


def scrub_paths(
    text: str,
    paths: Mapping[str | Path, str] | None = None,
    keys: Mapping[str, str] | None = None,
) -> str:
    """Return `text` without server paths.

    `paths` maps paths the server opened to what the client should read instead (its file
    name); `keys` does the same for trailing parts of paths (a storage key such as
    `jobs/<id>/input.ply`, wherever the storage root is). Other absolute paths are cut to
    their last component.
    """
    for path, name in sorted((paths or {}).items(), key=lambda item: -len(str(item[0]))):
        for form in _known_forms(path):
            if form and form != name:
                text = text.replace(form, name)
    suffixes = [(key.strip("/"), name) for key, name in (keys or {}).items() if key.strip("/")]

    def replace(match: re.Match[str]) -> str:
        token = match.group(0)
        stripped = token.rstrip(".")
        for suffix, name in suffixes:
            if stripped == suffix or stripped.endswith("/" + suffix):
                return name + token[len(stripped) :]
        if token.startswith("/"):
            return stripped.rsplit("/", 1)[-1] + token[len(stripped) :]
        return token

    return _PATH_TOKEN.sub(replace, text)
