"""`python -m diwa` runs the `diwa` command."""
from diwa.cli import main

main()
