"""Service settings: defaults < settings file (TOML) < environment (``BOOTH_*``) < command line.

The settings file is the one ``--config`` names, else the one ``BOOTH_SETTINGS_FILE`` names (set
empty: none), else ``/etc/booth/service.toml`` when it exists (:func:`settings_file_for`); a file
named explicitly must exist. Nothing is read at import time: ``load_settings`` builds a
``Settings`` when the service starts.
Settings refuse placeholder secrets: a configured ``admin_token`` that is empty, a well-known
placeholder or short is an error outside demo mode.
"""

from __future__ import annotations

import os
import tomllib
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from cameras.dds import DOMAIN_MAX, DOMAIN_MIN
from service.logs import LogFormat
from service.store import ServiceError

ENV_PREFIX = "BOOTH_"
SETTINGS_FILE_ENV = "BOOTH_SETTINGS_FILE"  # path of an optional TOML settings file
DEFAULT_SETTINGS_FILE = Path("/etc/booth/service.toml")  # used by the commands when present (deploy/INSTALL.md)
DEFAULT_DATA_DIR = Path("booth-data")
DEFAULT_PORT = 8000
DEFAULT_CRON = "0 3 * * *"  # nightly recalibration at 03:00 local time
DEFAULT_GRACE_S = 6 * 3600.0  # a missed night is caught up if the service starts within 6 h of it
DEFAULT_BODY_LIMIT_BYTES = 64 * 1024  # every request body is a small JSON object
DEFAULT_MIN_FREE_BYTES = 2**30  # kept free beyond a capture's own size (~100 MB for 12 x 4 frames at 848x480)
MIN_TOKEN_LENGTH = 32  # a secret shorter than this was typed by hand, not generated
PLACEHOLDER_TOKENS = frozenset({"changethis", "change-me", "changeme", "secret", "token", "admin", "password"})
LOOPBACK_HOSTS = ("localhost", "127.0.0.1", "::1")
_SETTINGS_FILE: ContextVar[Path | None] = ContextVar("settings_file", default=None)  # load_settings' file


class SettingsError(ServiceError):
    """Raised when the settings are invalid or unsafe; the message names the setting."""


class Settings(BaseSettings):
    """Everything the service can be configured with (units in the names)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid", frozen=True)

    data_dir: Path = DEFAULT_DATA_DIR
    host: str = "127.0.0.1"
    port: int = Field(DEFAULT_PORT, ge=1, le=65535)
    playback_dir: Path | None = None  # serve this recording set as the booth instead of live cameras
    booth_config: Path | None = None  # booth.toml of the live booth (default: <data_dir>/booth.toml)
    # the live booth also finds cameras served over DDS on this domain (`booth camera-host`); None: USB only
    dds_domain: int | None = Field(None, ge=DOMAIN_MIN, le=DOMAIN_MAX)
    demo: bool = False
    admin_token: SecretStr | None = None  # optional bootstrap admin token (else `booth token create`)
    allowed_hosts: list[str] = []  # Host headers accepted on state-changing requests ("*": any)
    cors_origins: list[str] = []  # CORS is off unless origins are listed here
    max_body_bytes: int = Field(DEFAULT_BODY_LIMIT_BYTES, gt=0)
    min_free_bytes: int = Field(DEFAULT_MIN_FREE_BYTES, ge=0)  # a capture must leave this much free on the disk
    workers: int = Field(2, ge=1)  # feature-extraction processes per calibration
    method: str | None = None  # calibration method of jobs that do not name one (None: the pipeline's default)
    auto_publish: bool = True  # a new version becomes current when it passes the quality gate
    gate_margin_mm: float = Field(1.0, ge=0)  # a camera may be this much worse than the current one
    gate_margin_deg: float = Field(0.1, ge=0)
    nightly_cron: str = DEFAULT_CRON  # "" disables the in-process scheduler (use the systemd timer)
    nightly_grace_s: float = Field(DEFAULT_GRACE_S, ge=0)
    nightly_height: int = Field(1, ge=1)  # height index where the cube is parked overnight
    nightly_captures: int = Field(1, ge=1)  # captures of the parked cube per night
    drift_threshold_mm: float = Field(5.0, gt=0)  # recalibrate when a camera drifted more than this
    drift_threshold_deg: float = Field(0.5, gt=0)
    log_format: LogFormat = LogFormat.JSON  # one JSON object per line (journald, log shippers), or "text"
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        file = _SETTINGS_FILE.get()
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if file is not None:
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=file))
        return tuple(sources)

    @field_validator("nightly_cron")
    @classmethod
    def _cron(cls, value: str) -> str:
        if value.strip():
            from service.nightly import parse_cron  # noqa: PLC0415 - nightly imports settings

            parse_cron(value)
        return value.strip()

    @model_validator(mode="after")
    def _dds_for_the_live_booth(self) -> Settings:
        if self.dds_domain is not None and self.playback_dir is not None:
            raise ValueError("dds_domain finds live cameras; a recording set served with playback_dir has none "
                             "(serve it over DDS with `booth camera-host --playback` instead)")
        return self

    @model_validator(mode="after")
    def _no_placeholder_token(self) -> Settings:
        if self.admin_token is None or self.demo:
            return self
        secret = self.admin_token.get_secret_value().strip()
        if not secret:
            raise ValueError("admin_token is empty; unset it or set a generated token")
        if secret.lower() in PLACEHOLDER_TOKENS or len(secret) < MIN_TOKEN_LENGTH:
            raise ValueError(
                f"admin_token is a placeholder or shorter than {MIN_TOKEN_LENGTH} characters; "
                "generate one with `booth token create --role admin`"
            )
        return self

    @property
    def database_path(self) -> Path:
        return self.data_dir / "booth.db"

    @property
    def sessions_dir(self) -> Path:
        return self.data_dir / "sessions"

    @property
    def versions_dir(self) -> Path:
        return self.data_dir / "versions"

    @property
    def booth_file(self) -> Path:
        return self.booth_config or self.data_dir / "booth.toml"

    def accepted_hosts(self) -> frozenset[str]:
        """Host names (without port) accepted on state-changing requests."""
        if self.allowed_hosts:
            return frozenset(host.lower() for host in self.allowed_hosts)
        return frozenset({self.host.lower(), *LOOPBACK_HOSTS})


def settings_file_for(config: Path | None) -> Path | None:
    """The settings file a command uses: ``--config``, else ``BOOTH_SETTINGS_FILE`` (empty: none),
    else ``/etc/booth/service.toml`` if it exists, else none."""
    if config is not None:
        return Path(config)
    named = os.environ.get(SETTINGS_FILE_ENV)
    if named is not None:
        return Path(named) if named else None
    return DEFAULT_SETTINGS_FILE if DEFAULT_SETTINGS_FILE.is_file() else None


def load_settings(*, settings_file: Path | Literal["environment"] | None = "environment", **overrides: Any) -> Settings:
    """Settings from the file, the environment and ``overrides`` (None values are ignored).

    ``settings_file``: the TOML file to read (it must exist), None for none; by default the one
    ``BOOTH_SETTINGS_FILE`` names, if any. Errors name the setting and the settings file.
    """
    if settings_file == "environment":
        variable = os.environ.get(SETTINGS_FILE_ENV)
        file, what = (Path(variable) if variable else None), f"{SETTINGS_FILE_ENV}={variable}"
    else:
        file, what = settings_file, f"settings file {settings_file}"
    named = f" (settings file {file}, or the environment)" if file is not None else ""
    if file is not None and not file.is_file():  # a typo in the path must not silently mean "defaults"
        raise SettingsError(f"{what}: no such settings file")
    token = _SETTINGS_FILE.set(file)
    try:
        return Settings(**{key: value for key, value in overrides.items() if value is not None})
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "settings"
        raise SettingsError(f"setting {where}: {first['msg'].removeprefix('Value error, ')}{named}") from error
    except RecursionError as error:  # tomllib recurses once per level of nested arrays or tables
        raise SettingsError(f"{file}: not valid TOML: nested too deeply") from error
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise SettingsError(f"{file}: not valid TOML: {error}") from error
    except ValueError as error:  # e.g. an integer of more than 4,300 digits, an environment value that is not JSON
        raise SettingsError(f"settings: {error}{named}") from error
    finally:
        _SETTINGS_FILE.reset(token)
