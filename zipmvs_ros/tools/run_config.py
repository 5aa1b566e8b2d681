"""Command-line options as a YAML file, derived from the tool's argparse parser.

A config file is a YAML mapping from option names (the long flag without its leading ``--``,
e.g. ``batch-size``) to values, plus the few non-option keys a tool declares (``extras``).
Nothing is listed by hand: :func:`parse_with_config` and :func:`options_to_config` read the
parser's actions, so an option added to the parser is understood by config files at once.

Values: a flag (``store_true``) is ``true`` / ``false``; an option taking several values
(``nargs``) or a repeatable one (``append``) is a list; ``null`` leaves an option whose default
is None at its default; every other value is what the flag takes on the command line (a
number, a path, ``384x512``). Options whose ``type`` prints back only through a function of its
own (such as ``parse_size``) name that function in ``formatters`` for :func:`options_to_config`.

Precedence: the parser's defaults, then the file, then the flags on the command line; a
repeatable option given on the command line replaces the file's list. Relative paths in a file
are taken from the working directory, as on the command line.
"""
from __future__ import annotations

import argparse
import difflib
import sys
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, NamedTuple, NoReturn

from zipmvs_ros.errors import ConfigError

#: The option that names the config file (``--config FILE``); never written into one.
CONFIG_DEST = "config"
#: Turns a parsed value back into the text its ``type`` function parses.
Formatters = Mapping[Callable[[str], Any], Callable[[Any], str]]


class ParsedRun(NamedTuple):
    """What :func:`parse_with_config` returns: the merged options, the file's non-option keys
    and the file (None without ``--config``)."""

    options: argparse.Namespace
    extras: dict[str, Any]
    path: Path | None


def _option_actions(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """Long option name (without ``--``) -> action, for every option a file may set."""
    out: dict[str, argparse.Action] = {}
    for action in parser._actions:  # argparse exposes no public list of its actions
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction)) or action.dest == CONFIG_DEST:
            continue
        longs = [s for s in action.option_strings if s.startswith("--")]
        if not longs:
            raise ConfigError(f"option {action.dest!r} has no long flag; config files name options by it")
        out[longs[0][2:]] = action
    return out


def load_config(path: str | Path) -> dict[str, Any]:
    """Read a config file: a YAML mapping with string keys."""
    from ruamel.yaml import YAML
    from ruamel.yaml.error import YAMLError

    file = Path(path)
    try:
        data = YAML(typ="safe", pure=True).load(file.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read config {file}: {exc.strerror or exc}") from exc
    except YAMLError as exc:
        raise ConfigError(f"config {file} is not valid YAML: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise ConfigError(f"config {file} must be a mapping of option names to values")
    return data


def _scalar_token(name: str, value: Any, source: str) -> str:
    if isinstance(value, (dict, list)):
        raise ConfigError(f"{source}: {name!r} takes one value, got {value!r}")
    return str(value)


def config_tokens(parser: argparse.ArgumentParser, mapping: Mapping[str, Any],
                  extras: Iterable[str] = (), source: str = "config") -> list[str]:
    """The command-line tokens that set the mapping's options (``extras`` keys are skipped).

    Raises:
        ConfigError: a key that is neither an option nor an extra (with the nearest names), or a
            value of the wrong kind (a non-boolean for a flag, a scalar for a list option).
    """
    actions = _option_actions(parser)
    allowed = set(extras)
    tokens: list[str] = []
    for name, value in mapping.items():
        if name in allowed:
            continue
        action = actions.get(name)
        if action is None:
            close = difflib.get_close_matches(name, [*actions, *allowed], n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ConfigError(f"{source}: unknown option {name!r}{hint}; the options are the long flags of "
                              f"{parser.prog} without '--' ({parser.prog} --help)")
        flag = f"--{name}"
        if value is None:
            if action.default is not None:
                raise ConfigError(f"{source}: {name!r} cannot be null (its default is {action.default!r})")
            continue
        if isinstance(action, argparse._CountAction):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ConfigError(f"{source}: {name!r} counts repetitions, give an integer >= 0, got {value!r}")
            tokens += [flag] * value
        elif action.nargs == 0:
            if not isinstance(value, bool):
                raise ConfigError(f"{source}: {name!r} is a flag, give true or false, got {value!r}")
            if value == action.const:
                tokens.append(flag)
        elif isinstance(action, argparse._AppendAction):
            for item in value if isinstance(value, list) else [value]:
                tokens += [flag, _scalar_token(name, item, source)]
        elif action.nargs not in (None, "?"):
            if not isinstance(value, list):
                raise ConfigError(f"{source}: {name!r} takes a list of values, got {value!r}")
            tokens += [flag, *(_scalar_token(name, item, source) for item in value)]
        else:
            tokens += [flag, _scalar_token(name, value, source)]
    return tokens


def _raise_config_error(source: str) -> Callable[[str], NoReturn]:
    def error(message: str) -> NoReturn:
        raise ConfigError(f"{source}: {message}")
    return error


def _only_given(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The parser, changed so that a parse sets only the options its tokens name."""
    for action in parser._actions:
        if not isinstance(action, argparse._HelpAction):
            action.default = argparse.SUPPRESS
            action.required = False
    return parser


def parse_with_config(make_parser: Callable[[], argparse.ArgumentParser], argv: list[str] | None = None,
                      extras: Iterable[str] = ()) -> ParsedRun:
    """Parse ``argv`` where ``--config FILE`` (an option of the parser, dest ``config``) supplies
    option values that the other flags override.

    Args:
        make_parser: builds a fresh parser (called several times: each parse changes one).
        argv: command-line tokens (None: ``sys.argv[1:]``).
        extras: non-option keys a file may hold; returned in :attr:`ParsedRun.extras`.

    Returns:
        The merged options (with ``config`` set to the file or None), the file's extras, the file.

    Raises:
        ConfigError: the file is unreadable, holds an unknown key or a bad value.
        SystemExit: bad command-line flags or a required option given nowhere (argparse's exit 2).
    """
    reference = make_parser()
    if not any(a.dest == CONFIG_DEST for a in reference._actions):
        raise ConfigError(f"{reference.prog} has no --{CONFIG_DEST} option")
    tokens = sys.argv[1:] if argv is None else list(argv)
    if "-h" in tokens or "--help" in tokens:
        reference.parse_args(tokens)  # prints the help (with the real defaults) and exits
    given = vars(_only_given(make_parser()).parse_args(tokens))
    path = given.get(CONFIG_DEST)
    from_file: dict[str, Any] = {}
    extra_values: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        mapping = load_config(path)
        extra_names = set(extras)
        extra_values = {k: v for k, v in mapping.items() if k in extra_names}
        file_parser = _only_given(make_parser())
        file_parser.error = _raise_config_error(f"config {path}")  # type: ignore[method-assign]
        from_file = vars(file_parser.parse_args(config_tokens(reference, mapping, extra_names, f"config {path}")))
    missing = [a for a in reference._actions if a.required and a.dest not in given and a.dest not in from_file]
    if missing:
        reference.error("the following arguments are required (on the command line or in --config): "
                        + ", ".join(a.option_strings[-1] for a in missing))
    for action in reference._actions:
        action.required = False
    defaults = vars(reference.parse_args([]))
    for action in reference._actions:  # a tuple default of a list option reads as the list a flag gives
        if action.nargs not in (None, "?", 0) and isinstance(defaults.get(action.dest), tuple):
            defaults[action.dest] = list(defaults[action.dest])
    merged = {**defaults, **from_file, **given, CONFIG_DEST: path}
    return ParsedRun(argparse.Namespace(**merged), extra_values, path)


def _plain(value: Any, fmt: Callable[[Any], str] | None) -> Any:
    if value is None:
        return None
    if fmt is not None:
        return fmt(value)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (bool, int, float, str)):
        return value
    raise ConfigError(f"cannot write {value!r} ({type(value).__name__}) into a config: give its type a formatter")


def options_to_config(parser: argparse.ArgumentParser, options: argparse.Namespace,
                      formatters: Formatters | None = None) -> dict[str, Any]:
    """Every option of the parser (in the parser's order) with its value in ``options``, as a
    mapping :func:`parse_with_config` reads back to the same values."""
    fmts = dict(formatters or {})
    out: dict[str, Any] = {}
    for name, action in _option_actions(parser).items():
        value = getattr(options, action.dest)
        fmt = fmts.get(action.type) if action.type is not None else None  # type: ignore[arg-type]
        if action.type is not None and fmt is None and action.type not in (int, float, str, Path):
            raise ConfigError(f"option --{name}: its type {getattr(action.type, '__name__', action.type)} "
                              "needs a formatter to be written into a config")
        if action.nargs == 0 or isinstance(action, argparse._CountAction):
            out[name] = value
        elif isinstance(action, argparse._AppendAction) or action.nargs not in (None, "?"):
            out[name] = None if value is None else [_plain(v, fmt) for v in value]
        else:
            out[name] = _plain(value, fmt)
    return out


def dump_config(mapping: Mapping[str, Any], header: str = "") -> str:
    """YAML text of a config (keys in the mapping's order), after ``header`` as '# ' comment lines."""
    import io

    from ruamel.yaml import YAML

    yaml = YAML(typ="safe", pure=True)
    yaml.default_flow_style = False
    yaml.sort_base_mapping_type_on_output = False  # type: ignore[assignment]
    buf = io.StringIO()
    yaml.dump(dict(mapping), buf)
    comment = "".join(f"# {line}".rstrip() + "\n" for line in header.splitlines())
    return comment + buf.getvalue()


__all__ = ["CONFIG_DEST", "ParsedRun", "config_tokens", "dump_config", "load_config", "options_to_config",
           "parse_with_config"]
