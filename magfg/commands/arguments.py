"""Checks shared by the commands: number types, output paths, options that apply to one choice only."""

import math
import os
from pathlib import Path


def _number(text, accept):
    value = float(text)
    if not (math.isfinite(value) and accept(value)):
        raise ValueError(text)
    return value


def finite(text):
    return _number(text, lambda v: True)


def positive(text):
    return _number(text, lambda v: v > 0)


def non_negative(text):
    return _number(text, lambda v: v >= 0)


def positive_int(text):
    value = int(text)
    if value < 1:
        raise ValueError(text)
    return value


# argparse names the type in its message: "invalid positive number value: 'nan'".
finite.__name__ = "finite number"
positive.__name__ = "positive number"
non_negative.__name__ = "non-negative number"
positive_int.__name__ = "positive integer"


def _same_file(a, b):
    if a.resolve() == b.resolve():
        return True
    return a.exists() and b.exists() and os.path.samefile(a, b)  # hard links


def output_file(path, option, inputs=()):
    """``path`` as a Path, checked before any work: named, not one of ``inputs``, in an existing folder."""
    if path is None:
        return None
    if not str(path).strip():
        raise ValueError(f"{option} is empty: name the file to write")
    out = Path(path)
    for given in inputs:
        if given is not None and _same_file(out, Path(given)):
            raise ValueError(f"{option} {path} is also an input ({given}); it would be overwritten: write elsewhere")
    if out.is_dir():
        raise ValueError(f"{option} {path} is a folder; name a file")
    if not out.resolve().parent.is_dir():
        raise ValueError(f"{option} {path}: folder {out.resolve().parent} does not exist")
    return out


def output_folder(path, option):
    """``path`` as a Path for a folder to write into (created if absent): named, not a file."""
    if path is None:
        return None
    if not str(path).strip():
        raise ValueError(f"{option} is empty: name the folder to write into")
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{option} {path} is a file; name a folder")
    return out


def refuse_inapplicable(options, chosen, choice_option):
    """Refuse options given for a choice they do not apply to.

    ``options`` maps a flag to (its value, the choices it applies to); a value that is not
    None means the flag was given (the parser's default is None).
    """
    for flag, (value, applies_to) in options.items():
        if value is not None and chosen not in applies_to:
            raise ValueError(f"{flag} applies to {choice_option} {' or '.join(applies_to)} only, not {chosen}")


def add_rig_option(parser):
    """--rig RIG.toml: the rig description to use instead of the shipped data/rig.toml."""
    parser.add_argument("--rig", metavar="RIG.toml", default=None,
                        help="rig description (default: the shipped data/rig.toml; see data/README.md)")


def rig_from_args(args):
    """The rig --rig names (the shipped one without it); a bad file is a ValueError naming it."""
    from magfg.core.rig import load_rig  # here: --help need not load numpy

    return load_rig(getattr(args, "rig", None))
