"""A console a person can read: library INFO lines go to the run's log file, not the terminal.

Every launcher calls ``setup(directory)`` at the start of ``main()``. Afterwards:

  * console (stderr, absl's handler or any other stream handler on the root logger): WARNING
    and above from everything, INFO from rmjax and the launcher itself (``rmjax``, ``launch``,
    ``configs``, ``data_pipelines``, ``__main__``); the INFO chatter of libraries (orbax, absl,
    jax, tensorflow, ...) is held back;
  * ``directory/log.txt`` (``LOG_FILE``, appended to, through ``etils.epath`` so a ``gs://`` run
    directory gets its log there): every record at INFO and above;
  * ``--verbosity=1`` (absl's flag, ``-v 1``) or ``show_libraries=True``: libraries' INFO lines
    on the console too.

Which code logged a record is read from the logger's name or, for ``absl.logging`` calls
(orbax uses absl logging as well as our launchers), from the file that made the call.
"""

from __future__ import annotations

import logging
import os
import pathlib
import sys

from absl import flags

import rmjax
from rmjax import paths

LOG_FILE = "log.txt"
OWN_PACKAGES = ("rmjax", "launch", "configs", "data_pipelines", "benchmarks", "__main__")
FILE_FORMAT = "%(asctime)s %(levelname)s %(name)s %(filename)s:%(lineno)d] %(message)s"


def _own_directories() -> tuple[str, ...]:
    """The directories whose files count as ours: the rmjax package and the checkout's folders."""
    library = pathlib.Path(rmjax.__file__).resolve().parent
    roots = {library.parent}
    main_file = getattr(sys.modules.get("__main__"), "__file__", None)
    if main_file:
        roots.add(pathlib.Path(main_file).resolve().parent.parent)
    own = {str(library) + os.sep}
    for root in roots:
        own.update(str(root / name) + os.sep for name in OWN_PACKAGES[1:-1])
    if main_file:
        own.add(str(pathlib.Path(main_file).resolve()))  # the script being run
    return tuple(sorted(own))


class ConsoleFilter(logging.Filter):
    """Passes WARNING and above, and INFO and below only from our own code (see the module docstring)."""

    def __init__(self, own_directories: tuple[str, ...]):
        super().__init__()
        self.own_directories = own_directories

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.WARNING:
            return True
        if record.name.split(".")[0] in OWN_PACKAGES:
            return True
        return os.path.abspath(record.pathname).startswith(self.own_directories)


def _console_handlers(root: logging.Logger) -> list[logging.Handler]:
    """absl's handler and any stream handler on the root logger (file handlers are not consoles)."""
    return [handler for handler in root.handlers
            if type(handler).__name__ == "ABSLHandler"
            or (isinstance(handler, logging.StreamHandler) and not isinstance(handler, logging.FileHandler))]


def _verbosity() -> int:
    try:
        return int(flags.FLAGS.verbosity) if flags.FLAGS.is_parsed() else 0
    except (AttributeError, flags.Error):
        return 0


def setup(directory: str | os.PathLike | None, *, show_libraries: bool | None = None) -> str | None:
    """Console and file logging for a launcher (module docstring); returns the log file's path
    (None without ``directory``). Calling it again replaces what an earlier call set up."""
    if show_libraries is None:
        show_libraries = _verbosity() >= 1
    root = logging.getLogger()
    root.setLevel(min(root.level or logging.INFO, logging.INFO))
    if not root.handlers:
        root.addHandler(logging.StreamHandler())
    for handler in root.handlers:
        for old in [f for f in handler.filters if isinstance(f, ConsoleFilter)]:
            handler.removeFilter(old)
        if isinstance(handler, _RunLogFile):
            root.removeHandler(handler)
            handler.close()
    if not show_libraries:
        console_filter = ConsoleFilter(_own_directories())
        for handler in _console_handlers(root):
            handler.addFilter(console_filter)
    if not directory:
        return None
    directory = paths.as_path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / LOG_FILE
    file_handler = _RunLogFile(path)
    file_handler.setLevel(logging.INFO)
    file_handler.setFormatter(logging.Formatter(FILE_FORMAT))
    root.addHandler(file_handler)
    return str(path)


class _RunLogFile(logging.FileHandler):
    """The run's ``log.txt`` (a type of its own so ``setup`` can find and replace it), opened
    through epath: a ``logging.FileHandler`` whose stream is ``epath.Path.open("a")``."""

    def __init__(self, path):
        self._path = path
        super().__init__(path, mode="a", encoding="utf-8")
        self.baseFilename = str(path)  # FileHandler's os.path.abspath would mangle a URI

    def _open(self):
        return self._path.open(self.mode)
