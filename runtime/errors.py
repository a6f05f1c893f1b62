"""runtime.InputError: the one error type for a damaged or invalid file (saved state, rig
JSON, model folder) and for a value that fails validation.

    try:
        rig = runtime.Rig.from_json("rig.json")
    except runtime.InputError as exc:
        print(exc.file, exc.field, exc)   # rig.json cameras[1].cam2lidar[1][0] rig.json: cameras[1]...: expected ...

str(exc) is one line, "<file>: <field>: <what was expected, what came>", where the file and
the field (a dotted path such as ``cameras[1].cam2lidar[1][0]`` or ``bank.cached_feature``)
are left out when unknown. It is a ValueError, so code that catches ValueError keeps working.
"""

from __future__ import annotations


class InputError(ValueError):
    """A file or value the runtime refuses. Attributes: file (str | None), field (str | None), detail (str)."""

    def __init__(self, field: str | None, detail: str, file=None):
        self.field = field or None
        self.detail = detail
        self.file = None if file is None else str(file)
        super().__init__(": ".join([p for p in (self.file, self.field) if p] + [detail]))

    def __reduce__(self):  # pickles (Ray, multiprocessing) with its fields
        return (InputError, (self.field, self.detail, self.file))

    def within(self, prefix: str | None = None, file=None) -> InputError:
        """The same error with `prefix` put before the field (``bank`` + ``next_id`` -> ``bank.next_id``)
        and `file` as the file (kept when None)."""
        field = self.field
        if prefix:
            field = prefix if not field else prefix + (field if field.startswith("[") else "." + field)
        return InputError(field, self.detail, self.file if file is None else file)


def describe(value, limit: int = 60) -> str:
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
