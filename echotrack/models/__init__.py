"""The bundled models. ``default/`` holds the trained `edge` model that ``eval``, ``export``, ``serve``
and ``demo`` use when no model is named (see ``default/MODEL_CARD.md``)."""

from __future__ import annotations

from pathlib import Path

DEFAULT_DIR = Path(__file__).resolve().parent / "default"


def resolve_weights(weights: str | Path | None) -> Path:
    """``None`` or ``"default"`` -> the bundled default model; anything else is a path, checked."""
    if weights is None or str(weights) == "default":
        path = DEFAULT_DIR / "model.pt"
        if not path.exists():
            raise FileNotFoundError(
                f"the bundled default model is missing ({path}); train one with `echotrack train` "
                "and pass --weights RUN_DIR"
            )
        return path
    path = Path(weights)
    if not path.exists():
        raise FileNotFoundError(f"weights not found: {path}")
    return path


def resolve_model_dir(model_dir: str | Path | None) -> Path:
    """The exported model directory (``manifest.json`` + graphs) that ``serve`` and ``demo`` run; None -> the
    bundled default. ``FileNotFoundError`` naming what is missing otherwise."""
    if model_dir is None:
        path = DEFAULT_DIR
        if not (path / "manifest.json").is_file():
            raise FileNotFoundError(
                f"the bundled default model is missing ({path / 'manifest.json'}); export one with "
                "`echotrack export` and pass --model DIR (or set ECHOTRACK_MODEL_DIR)"
            )
        return path
    path = Path(model_dir)
    if not (path / "manifest.json").is_file():
        raise FileNotFoundError(f"model directory {path} has no manifest.json (expected an `echotrack export` output)")
    return path
