"""The rl-zoo hyperparameter files that come with the package, found by name (``--conf-file dbd_cpu``).

A wheel carries ``zoo_configs/`` as ``sb3_dbd/zoo_configs``; a clone (or an editable install) has it beside the package.
"""

import difflib
from pathlib import Path

__all__ = ["packaged_configs", "resolve_conf_file"]

_SUFFIXES = (".yml", ".yaml")


def packaged_configs() -> dict[str, Path]:
    """:return: Each packaged YAML file by its name without the suffix (``"dbd_cpu"``), sorted by name."""
    package = Path(__file__).resolve().parent
    for folder in (package / "zoo_configs", package.parent / "zoo_configs"):
        if folder.is_dir():
            return {path.stem: path for path in sorted(folder.iterdir()) if path.suffix in _SUFFIXES}
    return {}


def resolve_conf_file(conf_file: str) -> str:
    """
    The file a ``--conf-file`` means: a path that exists wins; otherwise a packaged file's name, with or without
    ``.yml``.

    :param conf_file: The command line's value.
    :return: The path of the file.
    :raises ValueError: If it is neither, naming the closest packaged file and all of them.
    """
    if Path(conf_file).is_file():
        return conf_file
    name = conf_file[: -len(Path(conf_file).suffix)] if conf_file.endswith(_SUFFIXES) else conf_file
    configs = packaged_configs()
    if name in configs:
        return str(configs[name])
    close = difflib.get_close_matches(Path(name).name, list(configs), n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise ValueError(
        f"--conf-file {conf_file!r} is neither a file nor the name of a packaged config.{hint} "
        f"Packaged: {', '.join(configs) or 'none'}."
    )
