"""Frozen settings: the energy's weights (the paper's presets), the solver's settings, and TOML I/O."""

from __future__ import annotations

import dataclasses
import math
import os
import stat
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from bundlebody.errors import BundleBodyError

TERM_LETTERS = {"R": "reprojection", "P": "prior", "T": "temporal"}
MAX_SETTINGS_BYTES = 1_000_000
"""Largest settings (TOML) file read; real ones are a few hundred bytes."""
_POSITIVE_WEIGHTS = {"huber_2d", "huber_3d", "huber_camera", "huber_shape", "hinge_huber_px", "reference_image_size", "init_trust_m"}


def cache_root() -> Path:
    """bundlebody's one cache folder: ``$BUNDLEBODY_CACHE_DIR``, default ``~/.cache/bundlebody`` (created on
    demand by whoever writes into it: Anny's model data, the detector models, retargeted mocap)."""
    return Path(os.environ.get("BUNDLEBODY_CACHE_DIR", Path.home() / ".cache" / "bundlebody"))


def _real(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _shown(value: Any) -> str:
    """``repr(value)`` for an error message, short: a huge TOML integer (a hex literal has no digit limit in
    tomllib, and ``repr`` of an int past 4300 digits raises) is described by its size; long text is cut."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _finite(value: Any) -> bool:
    """A real number within float range (TOML integers may have any number of digits)."""
    try:
        return _real(value) and math.isfinite(value)
    except OverflowError:
        return False


@dataclass(frozen=True)
class EnergyWeights:
    """Weights and robust-function settings of the whole-video energy (paper eq. 1-8, appendix table).

    Units: 2D quantities in *reference pixels* (the frame rescaled so its longest side is
    ``reference_image_size``, the paper's ~450 px); 3D in metres; the camera in normalised image units
    (scale and translation divided by half the longest side), as the paper's HMR camera.

    Attributes:
        lambda_R: reprojection weight.
        lambda_I: stay-near-initialisation weight.
        lambda_beta: shape part of the initialisation prior (inside lambda_I).
        lambda_J: joint-angle (GMM) prior weight.
        lambda_1, lambda_2, lambda_3: temporal weights on 3D keypoints, 2D projections, camera.
        tau_R: outlier truncation of a frame's reprojection energy (robust variant), or None.
        tau_I: outlier truncation of a frame's initialisation energy (robust variant), or None.
        huber_2d: Huber threshold for 2D residuals (E_R with ``reprojection="huber"``, E_T's 2D term), reference
            px: 3, the paper's Huber "i.e. L1 error" beyond a few px, chosen on a tuning set of HDM05 clips that
            no reported figure uses (docs/RESULTS.md, "Robust functions"; 10 before).
        huber_3d: Huber threshold for 3D residuals (E_I, E_T's 3D term), metres (0.02 and 0.1 measured, no
            clear gain).
        huber_camera: Huber threshold for camera changes, normalised units (0.02 to 0.5: no measurable effect).
        huber_shape: Huber threshold for the shape residual, unconstrained units (0.2 to 5: no measurable effect).
        reprojection: ``"huber"`` (paper §3) or ``"hinge"`` (paper §4: zero below ``hinge_px``, then L1-like).
        hinge_px: the hinge's dead zone, reference px.
        hinge_huber_px: the hinge's quadratic corner after the dead zone, reference px; beyond it the hinge is
            L1 (the paper: "0 below 5 pixels, and behaves like the Huber loss (i.e. L1 error) otherwise"), so a
            frame's hinge error is in pixels and tau_R = 50 reads as "50 pixels total error".
        camera_translation_cap: robust variant: cap on the camera-translation change penalty, as a
            fraction of the image width (paper §4: 0.1), or None.
        penalise_camera_scale: False in the robust variant (paper §4: "we do not penalise camera scaling").
        use_reprojection, use_prior, use_temporal: switch terms off for ablations (E_R, E_P, E_T).
        reference_image_size: longest image side, px, that the weights above were tuned for.
        init_trust_m: E_I weighs each keypoint of the lifter's estimate by the lifter's own doubt: ``1 / (1 + (d /
            init_trust_m)^2)``, ``d`` m how far its poses for the image and the mirrored image disagree there
            (:func:`bundlebody.init.lifter.keypoint_trust`); None (the default): every keypoint weighs 1. 0.03 helps
            on mocap with detector noise and not on the Pose2Sim clips (docs/RESULTS.md, "Trusting the lifter per
            keypoint"); it needs the lifter's initialisation.
    """

    lambda_R: float = 1e-3
    lambda_I: float = 10.0
    lambda_beta: float = 0.2
    lambda_J: float = 1e-4
    lambda_1: float = 5.0
    lambda_2: float = 1e-4
    lambda_3: float = 2.0
    tau_R: float | None = None
    tau_I: float | None = None
    huber_2d: float = 3.0
    huber_3d: float = 0.05
    huber_camera: float = 0.1
    huber_shape: float = 1.0
    reprojection: str = "huber"
    hinge_px: float = 5.0
    hinge_huber_px: float = 1.0
    camera_translation_cap: float | None = None
    penalise_camera_scale: bool = True
    use_reprojection: bool = True
    use_prior: bool = True
    use_temporal: bool = True
    reference_image_size: float = 450.0
    init_trust_m: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "reprojection":
                if value not in ("huber", "hinge"):
                    raise BundleBodyError(f"must be 'huber' or 'hinge', got {_shown(value)}", where="reprojection")
            elif f.name.startswith("use_") or f.name == "penalise_camera_scale":
                if not isinstance(value, bool):
                    raise BundleBodyError(f"must be true or false, got {_shown(value)}", where=f.name)
            elif value is None and f.name in ("tau_R", "tau_I", "camera_translation_cap", "init_trust_m"):
                continue  # None: that robust part is off
            elif f.name in _POSITIVE_WEIGHTS:
                if not _finite(value) or value <= 0:
                    raise BundleBodyError(f"must be a finite positive number, got {_shown(value)}", where=f.name)
            elif not _finite(value) or value < 0:
                raise BundleBodyError(f"must be a finite non-negative number, got {_shown(value)}", where=f.name)

    def with_terms(self, letters: str) -> "EnergyWeights":
        """The same weights with only the named terms on: any of ``R``, ``P``, ``T`` (comma-separated or not)."""
        chosen = {c for c in letters.replace(",", "").replace("+", "").upper() if not c.isspace()}
        unknown = chosen - set(TERM_LETTERS)
        if unknown or not chosen:
            raise BundleBodyError(f"terms must be letters from R, P, T (got {letters!r})", where="--terms")
        return replace(
            self, use_reprojection="R" in chosen, use_prior="P" in chosen, use_temporal="T" in chosen
        )

    @property
    def robust(self) -> bool:
        """True for the in-the-wild variant (truncations on)."""
        return self.tau_R is not None or self.tau_I is not None


PRESETS: dict[str, EnergyWeights] = {
    # Paper appendix, Human 3.6M column.
    "h36m": EnergyWeights(),
    # Paper appendix, Kinetics column, with the §4 robust changes.
    "kinetics": EnergyWeights(
        lambda_I=0.2,
        lambda_beta=0.05,
        lambda_1=0.2,
        lambda_2=1e-3,
        lambda_3=20.0,
        tau_R=50.0,
        tau_I=2e-2,
        reprojection="hinge",
        camera_translation_cap=0.1,
        penalise_camera_scale=False,
    ),
}


@dataclass(frozen=True)
class SolverConfig:
    """Settings of the structured Levenberg-Marquardt solver (and the L-BFGS reference).

    Attributes:
        max_iterations: iteration cap (LM linearisations; L-BFGS iterations for the reference).
        relative_tolerance: LM stops when two accepted steps in a row each lower the energy by less than
            this fraction of ``max(|E|, E_start - E)`` (the energy, or the decrease made so far if that is
            larger: an energy near zero, as the robust preset's often is with its negative E_J, is no scale).
            On real motion the energy has long flat valleys (the redundant spine and shoulder bones,
            unobservable twists): past this point LM keeps moving poses along them for a tiny gain. The
            L-BFGS reference uses it as SciPy's ``ftol``.
        gradient_tolerance: stop when the gradient's max-norm falls below this.
        initial_damping: Marquardt damping factor at the start.
        min_diagonal: floor of the damped diagonal (keeps flat directions solvable).
        isotropic_damping: weight of the damping's isotropic part (see ``solve.blocks.damping_diagonal``).
        exact_switch: switch Huber curvature from IRLS weights to exact once a step gains less than
            this fraction of the energy.
        exact_curvature_floor: after that switch a robust row's curvature is ``max(rho''(r), floor * rho'(r) / r)``,
            at most 1: 0 is the exact curvature, which drops every row in Huber's linear region from the model and
            took 4 rejected steps in a row to damp after the switch; 1 keeps the IRLS weights throughout. Only the
            path changes: the gradient is exact either way, so the fixed point is the energy's minimum.
        threads: torch threads for one clip (1: parallelism comes from running clips side by side).
    """

    max_iterations: int = 100
    relative_tolerance: float = 1e-5
    gradient_tolerance: float = 1e-8
    initial_damping: float = 1e-3
    min_diagonal: float = 1e-6
    isotropic_damping: float = 0.1
    exact_switch: float = 1e-3
    exact_curvature_floor: float = 0.3
    threads: int = 1

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("max_iterations", "threads"):
                most = 1024 if f.name == "threads" else 10**9
                if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= most:
                    raise BundleBodyError(f"must be an integer from 1 to {most:,}, got {_shown(value)}", where=f.name)
            elif not _finite(value) or value < 0:
                raise BundleBodyError(f"must be a finite non-negative number, got {_shown(value)}", where=f.name)
            elif f.name == "exact_curvature_floor" and value > 1:
                raise BundleBodyError(f"must be a number from 0 to 1, got {_shown(value)}", where=f.name)


def preset(name: str) -> EnergyWeights:
    """A named preset (``h36m`` or ``kinetics``)."""
    try:
        return PRESETS[name]
    except KeyError:
        raise BundleBodyError(f"unknown preset {name!r} (have {', '.join(PRESETS)})", where="--preset") from None


def fit_settings(preset_name: str, terms: str | None = None, config: Path | None = None, max_iterations: int | None = None
                 ) -> tuple[EnergyWeights, SolverConfig]:  # fmt: skip
    """The weights and solver settings of one fit, assembled as every command does: the preset, its terms
    switched (``EnergyWeights.with_terms``, None: all), a settings TOML on top (:func:`load_settings`), then an
    iteration cap."""
    weights = preset(preset_name)
    if terms is not None:
        weights = weights.with_terms(terms)
    solver = SolverConfig()
    if config is not None:
        weights, solver = load_settings(config, weights, solver)
    if max_iterations is not None:
        solver = replace(solver, max_iterations=max_iterations)
    return weights, solver


def _overrides(cls: type, table: Any, where: str) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise BundleBodyError(f"must be a table of settings (a [section] of name = value lines), got {table!r}", where=where)
    known = {f.name: f for f in fields(cls)}
    out = {}
    for key, value in table.items():
        if key not in known:
            raise BundleBodyError(f"unknown setting {key!r} (known: {', '.join(sorted(known))})", where=where)
        out[key] = value
    return out


def load_settings(path: Path, weights: EnergyWeights, solver: SolverConfig) -> tuple[EnergyWeights, SolverConfig]:
    """Apply a TOML file's ``[energy]`` and ``[solver]`` tables (and an optional top-level ``preset``).

    Every problem -- no such file, a folder, a FIFO, a binary or oversized file, bad TOML, an unknown or
    mistyped setting, NaN -- raises a BundleBodyError naming the file, the table and the field.
    """
    where = str(path)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise BundleBodyError("settings file not found", where=where) from None
    except OSError as error:
        raise BundleBodyError(f"cannot read the settings file: {error.strerror or error}", where=where) from None
    if stat.S_ISDIR(info.st_mode):
        raise BundleBodyError("is a folder, expected a TOML settings file", where=where)
    if not stat.S_ISREG(info.st_mode):
        raise BundleBodyError("is not a regular file (a FIFO or a device?), expected a TOML settings file", where=where)
    if info.st_size > MAX_SETTINGS_BYTES:
        raise BundleBodyError(f"the settings file is {info.st_size:,} bytes; at most {MAX_SETTINGS_BYTES:,} are read", where=where)
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_SETTINGS_BYTES + 1)
    except OSError as error:
        raise BundleBodyError(f"cannot read the settings file: {error.strerror or error}", where=where) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise BundleBodyError("not a TOML text file (it is not UTF-8 text; a binary file?)", where=where) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise BundleBodyError(f"not valid TOML: {error}", where=where) from None
    except RecursionError:
        raise BundleBodyError("not valid TOML: nested too deeply", where=where) from None
    except ValueError as error:  # tomllib lets int()'s "Exceeds the limit (4300 digits)" through
        raise BundleBodyError(f"not usable TOML: {error}".split(";")[0], where=where) from None
    unknown = set(data) - {"preset", "energy", "solver"}
    if unknown:
        raise BundleBodyError(f"unknown tables {sorted(unknown)} (use [energy], [solver], preset)", where=where)
    if "preset" in data:
        if not isinstance(data["preset"], str):
            raise BundleBodyError(f"must be a preset name ({', '.join(PRESETS)}), got {data['preset']!r}", where=f"{where} preset")
        try:
            weights = preset(data["preset"])
        except BundleBodyError as error:
            raise BundleBodyError(str(error).removeprefix("--preset: "), where=f"{where} preset") from None
    for table, cls in (("energy", EnergyWeights), ("solver", SolverConfig)):
        if table not in data:
            continue
        here = f"{where} [{table}]"
        changes = _overrides(cls, data[table], here)
        try:
            if cls is EnergyWeights:
                weights = replace(weights, **changes)
            else:
                solver = replace(solver, **changes)
        except BundleBodyError as error:  # names the field; add the file and the table
            raise BundleBodyError(str(error), where=here) from None
    return weights, solver


def settings_dict(weights: EnergyWeights, solver: SolverConfig) -> dict[str, Any]:
    """Plain dict of both settings (for fits files and summaries)."""
    return {"energy": dataclasses.asdict(weights), "solver": dataclasses.asdict(solver)}


def weights_from_settings(energy: dict[str, Any]) -> EnergyWeights:
    """The inverse of :func:`settings_dict`'s ``energy`` part: weights from a stored dict, keeping the fields this
    version knows (a newer file's extra fields are ignored). Raises BundleBodyError on an invalid value."""
    known = {f.name for f in dataclasses.fields(EnergyWeights)}
    try:
        return EnergyWeights(**{k: v for k, v in energy.items() if k in known})
    except TypeError as error:
        raise BundleBodyError(str(error), where="energy settings") from None


__all__ = ["EnergyWeights", "SolverConfig", "PRESETS", "preset", "load_settings", "settings_dict", "weights_from_settings"]
