"""runtime.errors: the one family of errors a user can fix, all under runtime.Sparse4DError.

    try:
        rig = runtime.Rig.from_json("rig.json")
    except runtime.InputError as exc:
        print(exc.file, exc.field, exc)   # rig.json cameras[1].cam2lidar[1][0] rig.json: cameras[1]...: expected ...

Every error of the project that names something the user can change (a file, a field, an argument, a
recording, a dataset, a missing extra) subclasses Sparse4DError; its str() is the one line a tool
prints. A tool catches Sparse4DError and nothing wider (runtime.apps.cli.run_cli), so any other
exception is a bug and keeps its traceback. Each subclass keeps the builtin type it was before
(InputError, DatasetError, BagError, ... are ValueErrors; MissingFile is a FileNotFoundError;
MissingExtra an ImportError), so code that catches those keeps working.

InputError is the error of a damaged or invalid file (saved state, rig JSON, model folder) and of
a value that fails validation. str(exc) is one line, "<file>: <field>: <what was expected, what
came>", where the file and the field (a dotted path such as ``cameras[1].cam2lidar[1][0]`` or
``bank.cached_feature``) are left out when unknown.
"""

from __future__ import annotations

from .protocols import StrPath


class Sparse4DError(Exception):
    """The base of every error a user can fix; str(exc) is the line a tool prints (exit code 2)."""


class InputError(Sparse4DError, ValueError):
    """A file or value the runtime refuses. Attributes: file (str | None), field (str | None), detail (str)."""

    def __init__(self, field: str | None, detail: str, file: StrPath | None = None) -> None:
        self.field = field or None
        self.detail = detail
        self.file = None if file is None else str(file)
        super().__init__(": ".join([p for p in (self.file, self.field) if p] + [detail]))

    def __reduce__(
        self,
    ) -> tuple[type[InputError], tuple[str | None, str, str | None]]:  # pickles (Ray, multiprocessing) with its fields
        return (InputError, (self.field, self.detail, self.file))

    def within(self, prefix: str | None = None, file: StrPath | None = None) -> InputError:
        """The same error with `prefix` put before the field (``bank`` + ``next_id`` -> ``bank.next_id``)
        and `file` as the file (kept when None)."""
        field = self.field
        if prefix:
            field = prefix if not field else prefix + (field if field.startswith("[") else "." + field)
        return InputError(field, self.detail, self.file if file is None else file)


class MissingFile(Sparse4DError, FileNotFoundError):
    """A file or folder the user named is not there (a FileNotFoundError); the message names it."""


class MissingExtra(Sparse4DError, ImportError):
    """A feature whose optional extra is not installed (an ImportError); the message names the pip command."""


def describe(value: object, limit: int = 60) -> str:
    """A short, safe description of a value read from a file, for an error message."""
    if isinstance(value, bool) or value is None:
        return repr(value)
    if isinstance(value, int):
        if abs(value) >= 10**20:  # str() of a huge int is slow, or refused past 4300 digits
            return f"an integer of about {int(abs(value).bit_length() * 0.30103) + 1} digits"
        return repr(value)
    try:
        text = repr(value)
    except (ValueError, RecursionError):  # e.g. an integer past Python's digit limit inside a list
        text = None
    if isinstance(value, (list, tuple)) and (text is None or len(text) > limit):
        return f"a list of {len(value)}"
    if isinstance(value, dict) and (text is None or len(text) > limit):
        return f"an object with keys {sorted(map(str, value))[:6]}"
    if text is None:
        return f"a {type(value).__name__}"
    return text if len(text) <= limit else text[: limit - 3] + "..."
