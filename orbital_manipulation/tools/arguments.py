"""argparse value types of the tools, from the schema's one number check (``core.spec.cli_number``).

argparse turns a refused value into ``error: argument --NAME: ...`` and exit status 2.
"""

from __future__ import annotations

from orbital_manipulation.core.spec import Num, cli_number

positive_int = cli_number(Num(integer=True, min=1))          # a count, a number of workers
non_negative_int = cli_number(Num(integer=True, min=0))      # a seed
positive_float = cli_number(Num(gt=0.0))                     # finite and > 0: seconds, millimetres
