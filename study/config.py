"""The study's settings: the ``[study]`` section of a run's ``config.toml``, checked once.

Every option has a default (the paper's design: 50 sets, 10 workers, 3 showings); a wrong type or an
unknown key is one line naming the file and the key, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, fields
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any

from evalkit.config import register_section, unknown
from evalkit.errors import EvalkitError, OptionError

SANDBOX_SUBMIT = "https://workersandbox.mturk.com/mturk/externalSubmit"
PRODUCTION_SUBMIT = "https://www.mturk.com/mturk/externalSubmit"


@dataclass(frozen=True)
class StudyConfig:
    # design
    sets: int = 50
    seed: int = 0
    workers: int = 10  # W: workers per pair (= assignments per HIT)
    repetitions: int = 3  # R: showings of each pair to each worker
    pairs_per_hit: int = 10  # K: 10 pairs x 3 showings = 30 comparisons, about 10 minutes
    # sentinel comparisons per HIT (ground truth vs sentinel_source); 0 = none; None (unset) = 2 when the
    # run has layouts of the sentinel source, else none
    sentinels: int | None = None
    sentinel_source: str = "random"
    methods: tuple[str, ...] | None = None  # None: every source but ground truth and the sentinel source
    # Mechanical Turk
    title: str = "Which room looks more realistic?"
    description: str = "Watch two short animations of furnished rooms and say which one looks more realistic."
    keywords: str = "image, video, comparison, rooms, furniture, realism"
    reward: str = "1.00"  # US dollars per assignment, as the API wants it
    lifetime_seconds: int = 7 * 24 * 3600
    duration_seconds: int = 3600
    auto_approval_delay_seconds: int = 3 * 24 * 3600
    min_approval_rate: int = 95  # percent; 0 = no requirement
    min_approved: int = 500  # number of approved HITs; 0 = no requirement
    locales: tuple[str, ...] = ("US",)  # ISO country codes; empty = anywhere
    masters: bool = False
    sandbox: bool = True
    media_base_url: str = ""  # where renders/ is hosted for MTurk, e.g. https://host/run/renders
    # local server: an assignment not submitted within this many seconds is released (its slot freed)
    assignment_timeout: int = 3600
    # analysis
    consistency_points: int = 2  # answers to one pair more than this far apart are inconsistent
    consistency_share: float = 0.10  # a worker inconsistent on more than this share of pairs is dropped
    min_seconds: float = 10.0  # a worker faster than this per comparison on average is dropped
    sentinel_fail_share: float = 0.5  # a worker failing more than this share of sentinels is dropped
    bootstrap: int = 2000

    @property
    def submit_url(self) -> str:
        return SANDBOX_SUBMIT if self.sandbox else PRODUCTION_SUBMIT

    def analysis_settings(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in ANALYSIS_KEYS}

    def as_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        for k in ("methods", "locales"):
            if out[k] is not None:
                out[k] = list(out[k])
        return out


ANALYSIS_KEYS = ("consistency_points", "consistency_share", "min_seconds", "sentinel_fail_share", "bootstrap")
_INTS_POSITIVE = ("sets", "workers", "repetitions", "pairs_per_hit", "lifetime_seconds", "duration_seconds",
                  "bootstrap", "assignment_timeout")  # fmt: skip
_INTS_NONNEG = ("min_approval_rate", "min_approved", "auto_approval_delay_seconds", "consistency_points")
_STRINGS = ("sentinel_source", "title", "description", "keywords", "media_base_url")
_BOOLS = ("masters", "sandbox")
_SHARES = ("consistency_share", "sentinel_fail_share")
# sane bounds: far beyond any real study, small enough that a typo fails at once instead of running on
_MAXIMUM = {"sets": 100_000, "workers": 10_000, "repetitions": 100, "pairs_per_hit": 1_000, "bootstrap": 1_000_000,
            "consistency_points": 100, "min_approved": 10**9, "lifetime_seconds": 366 * 86400,
            "duration_seconds": 366 * 86400, "auto_approval_delay_seconds": 366 * 86400}  # fmt: skip


def parse_study_config(section: dict[str, Any] | None, where: str = "config.toml") -> StudyConfig:
    """Check a ``[study]`` table and return the settings; ``where`` names the file in errors."""
    section = dict(section or {})
    known = {f.name for f in fields(StudyConfig)}
    out: dict[str, Any] = {}

    def bad(key: str, message: str) -> EvalkitError:
        return OptionError(where, key, message, section="study")

    for key, value in section.items():
        if key not in known:
            raise bad(key, unknown("option", key, sorted(known)))
        if key in _INTS_POSITIVE + _INTS_NONNEG or key == "seed":
            if isinstance(value, bool) or not isinstance(value, int):
                raise bad(key, f"expected a whole number, got {value!r}")
            if key in _INTS_POSITIVE and value <= 0:
                raise bad(key, f"must be positive, got {value}")
            if key in _INTS_NONNEG and value < 0:
                raise bad(key, f"must be >= 0, got {value}")
            if value > _MAXIMUM.get(key, 2**63 - 1):
                raise bad(key, f"must be <= {_MAXIMUM.get(key, 2**63 - 1)}, got {value}")
        elif key == "sentinels":
            if isinstance(value, bool):
                value = 2 if value else 0
            elif not isinstance(value, int) or value < 0:
                raise bad(key, f"expected true/false or a count >= 0, got {value!r}")
        elif key in _STRINGS:
            if not isinstance(value, str):
                raise bad(key, f"expected a string, got {value!r}")
        elif key in _BOOLS:
            if not isinstance(value, bool):
                raise bad(key, f"expected true or false, got {value!r}")
        elif key in ("methods", "locales"):
            if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
                raise bad(key, f"expected a list of names, got {value!r}")
            if len(set(value)) != len(value):
                raise bad(key, "names repeated")
            if key == "methods" and not value:
                raise bad(key, "empty list: name at least one method")
            if key == "locales" and not all(re.fullmatch(r"[A-Z]{2}", v) for v in value):
                raise bad(key, f"expected two-letter country codes such as \"US\", got {value!r}")
            value = tuple(value)
        elif key == "reward":
            value = _reward(value, bad)
        elif key in _SHARES or key == "min_seconds":
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise bad(key, f"expected a number, got {value!r}")
            if not -1 <= value <= 86400:  # a share, or seconds per comparison; compared before float()
                raise bad(key, f"out of range, got {value}")
            value = float(value)
            if not value >= 0 or (key in _SHARES and value > 1):
                raise bad(key, f"out of range, got {value}")
        out[key] = value
    cfg = StudyConfig(**out)
    if cfg.assignment_timeout > 7 * 24 * 3600:
        raise bad("assignment_timeout", f"at most a week (604800 s), got {cfg.assignment_timeout}")
    if cfg.min_approval_rate > 100:
        raise bad("min_approval_rate", f"a percentage, got {cfg.min_approval_rate}")
    if cfg.media_base_url and not re.match(r"https?://[^\s]+$", cfg.media_base_url):
        raise bad("media_base_url", f"expected an http(s) URL, got {cfg.media_base_url!r}")
    return cfg


def _reward(value: Any, bad) -> str:
    if isinstance(value, bool) or not isinstance(value, str | int | float):
        raise bad("reward", f"expected dollars such as \"0.50\", got {value!r}")
    try:
        amount = Decimal(str(value).lstrip("$"))
    except InvalidOperation:
        raise bad("reward", f"expected dollars such as \"0.50\", got {value!r}") from None
    if not amount.is_finite() or amount < Decimal("0.01"):
        raise bad("reward", f"must be at least 0.01 dollars, got {value!r}")
    return f"{amount.quantize(Decimal('0.01'))}"


def load_study_config(config_path: Path) -> StudyConfig:
    """The ``[study]`` section of a run's config (defaults when the file or section is absent)."""
    from evalkit.run import load_toml

    if not Path(config_path).exists():
        return StudyConfig()
    data = load_toml(config_path)
    section = data.get("study", {})
    if not isinstance(section, dict):
        raise EvalkitError(f"{config_path}: [study] must be a table")
    return parse_study_config(section, where=str(config_path))


def _check_section(section) -> None:
    """The run config's ``[study]`` section, checked as the study stages will read it."""
    parse_study_config(section.values, where=str(section.path))


register_section("study", {f.name: None for f in fields(StudyConfig)}, _check_section)
