"""The leaf fields of the config dataclasses, for the tests that go over every config key."""
import dataclasses
import typing


def config_leaves(cls, prefix=""):
    """(dotted key, annotation) of every leaf field of a config dataclass, recursively."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            yield from config_leaves(t, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", t
