"""``python -m trainers.report``."""
from trainers.report import main

main()
