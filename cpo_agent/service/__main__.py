"""python -m cpo_agent.service"""

from cpo_agent.service.main import main

main()
