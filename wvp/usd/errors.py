"""Errors for bad USD input or output, and pxr's error text made readable on one line."""

from __future__ import annotations

import re


class UsdPipelineError(ValueError):
    """A USD input/output problem the user must fix; the message names the file, prim and time code."""


_TF_ERROR = re.compile(r"Error in '[^']*' at line \d+ in file [^:]*: '(.*?)'(?=\s*(?:Error in |$))", re.DOTALL)


def tf_message(exc: BaseException) -> str:
    """The user-facing text of a pxr error (``Tf.ErrorException``) on one line: the quoted messages only,
    without pxr's internal function names, source files and line numbers; other errors as they are."""
    text = str(exc).strip()
    parts = [" ".join(m.split()) for m in _TF_ERROR.findall(text)]
    return "; ".join(p for p in parts if p) or " ".join(text.split())
