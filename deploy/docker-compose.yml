# The stack in real time (15 minutes per step, until stopped):  docker compose -f deploy/docker-compose.yml up
# Each service's command is the one the local launcher runs (services/stack.py SERVICE_COMMANDS; checked by
# tests/test_deploy.py). Start order is gated by healthchecks: router -> dso_feed -> cpo_agent -> simulator.
x-service: &service
  image: v2g-pi-td3:0.1.0
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  stop_grace_period: 10s

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "8000"]
    ports:
      - "127.0.0.1:7447:7447"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/local/router"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  dso_feed:
    <<: *service
    command: ["python", "-m", "dso_feed"]
    environment:
      DSO_FEED_ROUTER: tcp/router:7447
      DSO_FEED_FEEDER: 34bus
      DSO_FEED_SITE: site1
      DSO_FEED_CHARGERS: "150"
      DSO_FEED_SEED: "1"
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "--token", "alive/site1/dso_feed", "--router", "tcp/router:7447"]
      interval: 10s
      timeout: 8s
      retries: 10
      start_period: 20s
    depends_on:
      router:
        condition: service_healthy

  cpo_agent:
    <<: *service
    command: ["python", "-m", "cpo_agent.service"]
    environment:
      CPO_AGENT_ROUTER: tcp/router:7447
      CPO_AGENT_FEEDER: 34bus
      CPO_AGENT_SITE: site1
      CPO_AGENT_CHARGERS: "150"
      CPO_AGENT_POLICY: pi_td3
      CPO_AGENT_HTTP_HOST: 0.0.0.0
      CPO_AGENT_HTTP_PORT: "8000"
      CPO_AGENT_FEED_TIMEOUT_S: "30"
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "--http", "http://127.0.0.1:8000/health"]
      interval: 10s
      timeout: 8s
      retries: 10
      start_period: 30s
    depends_on:
      dso_feed:
        condition: service_healthy

  simulator:
    <<: *service
    command: ["python", "-m", "simulator.service"]
    environment:
      SIM_ROUTER: tcp/router:7447
      SIM_FEEDER: 34bus
      SIM_SITE: site1
      SIM_CHARGERS: "150"
      SIM_SEED: "1"
      SIM_STEP_SECONDS: "900"
      SIM_DAYS: "0"
      SIM_SETPOINT_TIMEOUT_S: "60"
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "--token", "alive/site1/simulator", "--router", "tcp/router:7447"]
      interval: 10s
      timeout: 8s
      retries: 10
      start_period: 20s
    depends_on:
      cpo_agent:
        condition: service_healthy
