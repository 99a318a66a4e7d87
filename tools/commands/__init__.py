"""The `coopcruise` commands, a module per group; `tools.cli` parses the arguments."""
