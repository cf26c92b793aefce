"""The one command line of train and train_semantic: a Command names the tool, its config class
(whose fields are the options: options.py) and the function that trains it; `main` parses,
builds the config, trains (alone or under torchrun) and reports, or refuses a bad input with
one line on stderr and exit status 2."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, Protocol, TypeVar

import torch

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.training.options import config_from, parser
from pcpnet_ros.training.run_control import RunControl
from pcpnet_ros.training.state import Position

__all__ = ["Command", "Outcome"]


class Outcome(Protocol):
    """What a tool's training function returns, as the command reports it."""

    @property
    def position(self) -> Position: ...

    @property
    def validation(self) -> str | None:
        """The last validation's headline, as a line ("[val] ..."), or None without one."""
        ...

    @property
    def written(self) -> Sequence[Path]:
        """The files and folders the run wrote."""
        ...


ConfigT = TypeVar("ConfigT", bound=RunControl)


@dataclass(frozen=True)
class Command(Generic[ConfigT]):
    """A training tool: its name, description, config class and training function."""

    prog: str
    description: str
    config: type[ConfigT]
    train: Callable[[ConfigT], Outcome]

    def parser(self) -> argparse.ArgumentParser:
        """The tool's parser: one option per config field (options.py)."""
        return parser(self.config, self.prog, self.description)

    def main(self, argv: list[str] | None = None) -> int:
        """Entry point; returns the exit status (2 with one line on stderr on a bad input)."""
        args = self.parser().parse_args(argv)
        try:
            result = self.train(config_from(self.config, args))
            speaking = not torch.distributed.is_initialized() or torch.distributed.get_rank() == 0
        except PcpnetError as error:
            print(f"{self.prog}: error: {error}", file=sys.stderr)
            return 2
        finally:
            if torch.distributed.is_initialized():  # started by the training under torchrun
                torch.distributed.destroy_process_group()
        if not speaking:  # under torchrun, rank 0 reports
            return 0
        if result.validation is not None:
            print(result.validation)
        written = ", ".join(str(path) for path in result.written)
        print(f"[done] step {result.position.step}: wrote {written}")
        return 0
