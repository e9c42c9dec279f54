from cpo_agent.csms.main import main

main()
