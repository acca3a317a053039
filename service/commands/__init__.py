"""CLI subcommands. Each module exposes `configure(parser)` and `main(args) -> int`;
`service/cli.py` registers them and turns PatchflowInputError into exit code 2."""
