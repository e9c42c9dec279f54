"""python -m simulator.service"""

from simulator.service.main import main

main()
