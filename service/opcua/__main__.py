"""`python -m service.opcua WHAT ...`: the same as `apc bridge WHAT ...`, without loading the other subcommands."""

import argparse
import sys

from service.opcua import cli

parser = argparse.ArgumentParser(prog="python -m service.opcua", description=cli.__doc__.splitlines()[0])
cli.add_arguments(parser)
sys.exit(cli.run(parser.parse_args()))
