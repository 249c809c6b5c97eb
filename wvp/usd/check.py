"""Stage validation: composition errors and UsdUtils compliance checks of a written stage."""

from __future__ import annotations

import os

from pxr import Usd  # Tf.ErrorException is a RuntimeError

from .errors import UsdPipelineError, tf_message
from .paths import _ar_resolves


def validate_stage(path) -> tuple[list[str], list[str]]:
    """Run every registered UsdValidation validator on the stage at ``path``, with no filter.

    Returns ``(errors, warnings)``: messages as ``"[validator] sites: message"``. ``errors`` are those of
    type ``Error``; every other reported type (``Warn``, ``Info``, any a later usd-core adds) is a warning,
    prefixed with its type when it is not ``Warn``.
    Raises UsdPipelineError when the file is missing or the stage cannot be opened.
    """
    from pxr import UsdValidation

    if not os.path.isfile(str(path)) and not _ar_resolves(str(path)):
        raise UsdPipelineError(f"{path}: no such file")
    try:
        stage = Usd.Stage.Open(str(path))
    except RuntimeError as exc:  # Tf.ErrorException
        raise UsdPipelineError(f"{path}: cannot open stage: {tf_message(exc)}") from None
    if stage is None:
        raise UsdPipelineError(f"{path}: cannot open stage")
    kinds = UsdValidation.ValidationErrorType
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors, warnings = [], []
    for err in UsdValidation.ValidationContext(validators).Validate(stage):
        if err.HasNoError():
            continue
        validator = err.GetValidator()
        name = str(validator.GetMetadata().name) if validator else str(err.GetName())
        sites = ", ".join(_site_text(s) for s in err.GetSites()) or str(path)
        text = f"[{name}] {sites}: {' '.join(str(err.GetMessage()).split())}"
        kind = err.GetType()
        if kind == kinds.Error:
            errors.append(text)
        elif kind == kinds.Warn:
            warnings.append(text)
        else:
            warnings.append(f"({getattr(kind, 'displayName', kind)}) {text}")
    return errors, warnings


def _site_text(site) -> str:
    """Where a validation error is: the prim or property path, else the layer."""
    if site.IsPrim() or site.IsProperty():
        return str(site.GetPrim().GetPath() if site.IsPrim() else site.GetProperty().GetPath())
    layer = site.GetLayer()
    return str(layer.identifier) if layer else "stage"
