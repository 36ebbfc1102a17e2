"""Command-line glue: click commands that parse options, call one stage function, report."""
