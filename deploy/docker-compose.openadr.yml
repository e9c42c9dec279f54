# The DSO speaks OpenADR 3 (limits only): with deploy/docker-compose.yml and --profile openadr, the agent is the
# CPO's VEN of the vtn service instead of reading the DSO feed (stack.launch --dso-interface openadr3 does the same
# locally). deploy/openadr/ven.json comes from python -m stack.openadr (its vtn_url https://vtn:8443, its CA the
# DSO's). The DSO publishes its program and limits with python -m dso_feed.vtn.publish (bl.json's credentials).
services:
  cpo_agent:
    environment:
      CPO_AGENT_DSO_INTERFACE: openadr3
      CPO_AGENT_OPENADR: /openadr/ven.json
    volumes:
      - ./openadr/ven.json:/openadr/ven.json:ro
      - ./openadr/ca.pem:/openadr/ca.pem:ro
    depends_on:
      vtn:
        condition: service_healthy
  simulator:
    environment:
      SIM_DSO_FEED: "false"
