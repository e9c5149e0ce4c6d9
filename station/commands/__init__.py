"""`srt-station` subcommands, one module each; every module exposes `register(subparsers)`."""
