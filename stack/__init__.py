"""The local stack on top of every service: the launcher (`python -m stack.launch`, what `make demo` runs), the
process supervisor (`stack.local`), the dashboard's browser check and its screenshot."""
