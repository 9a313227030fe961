"""The API token: where it comes from and how a request proves it has it.

The token is `api.token` from the config, or one generated at first start and kept in
`<api.state_dir>/token` (file 0600, directory 0700) so it survives restarts and only the daemon's
user can read it. Comparison is constant-time so the token cannot be guessed byte by byte.
"""
from __future__ import annotations

import hmac
import os
import secrets
import stat
from pathlib import Path
from typing import Mapping, Optional

from sublayer.core.errors import SublayerError

TOKEN_FILE = "token"


class TokenError(SublayerError):
    """The token could not be loaded or created; the message names the config key or file."""


def ensure_state_dir(state_dir: str) -> Path:
    """Create the state directory 0700 if missing; refuse a path that is not a directory."""
    path = Path(state_dir).expanduser()
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise TokenError(f"api.state_dir: cannot create {path}: {exc.strerror}") from None
    if not path.is_dir():
        raise TokenError(f"api.state_dir: {path} is not a directory")
    return path


def load_token(api_cfg: Mapping) -> str:
    """The configured token, else the stored one, else a new one written 0600 to the state dir."""
    configured = str(api_cfg.get("token") or "").strip()
    if configured:
        return configured
    state = ensure_state_dir(str(api_cfg.get("state_dir") or "/var/lib/sublayer"))
    # The directory may pre-exist with a wider mode (e.g. created by hand); narrow it.
    try:
        if stat.S_IMODE(state.stat().st_mode) & 0o077:
            os.chmod(state, 0o700)
    except OSError:
        pass
    path = state / TOKEN_FILE
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return _read_token(path)
    except OSError as exc:
        raise TokenError(f"api.state_dir: cannot write {path}: {exc.strerror}") from None
    token = secrets.token_urlsafe(32)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token


def _read_token(path: Path) -> str:
    try:
        if stat.S_IMODE(path.stat().st_mode) & 0o077:
            os.chmod(path, 0o600)
        token = path.read_text().strip()
    except OSError as exc:
        raise TokenError(f"{path}: cannot read the API token: {exc.strerror}") from None
    if not token:
        raise TokenError(f"{path}: the API token file is empty (delete it to generate a new one)")
    return token


def presented_token(headers: Mapping[str, str], query: Optional[Mapping[str, str]] = None) -> Optional[str]:
    """The token a request carries: X-Api-Key, Authorization: Bearer, or (WebSocket) ?token=."""
    key = headers.get("X-Api-Key")
    if key:
        return key.strip()
    auth = headers.get("Authorization", "")
    scheme, _, value = auth.partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip()
    if query is not None and query.get("token"):
        return query["token"].strip()
    return None


def token_matches(presented: Optional[str], token: str) -> bool:
    if not presented:
        return False
    return hmac.compare_digest(presented.encode("utf-8", "replace"), token.encode("utf-8"))
