# The stack in real time (15 minutes per step, until stopped), mutual TLS and access control on every link:
# The containers run as uid 10001 (deploy/Dockerfile) and the keys are mode 0600, so issue them for that user:
#   sudo python -m services.certs --out deploy/certs --owner 10001:10001        # once per deployment
#   sudo python -m services.charge_points --out deploy/charge_points --chargers 150 --owner 10001:10001
#   sudo python -m services.records issue-secrets --out deploy/records --owner 10001:10001
#   docker compose -f deploy/docker-compose.yml up
# Two zenoh routers in a mesh (router, router2), services split between them (python -m stack.launch --routers 2).
# Each service's command is the one the local launcher runs (stack/local.py SERVICE_COMMANDS; checked by
# tests/stack/test_deploy.py). Start order is gated by healthchecks: router -> router2, dso_feed -> cpo_agent -> csms -> simulator.
# The chargers are reached through OCPP: the CSMS gateway (wss://, basic auth per charge point, published on the
# host's loopback port 9000) steers the simulator's emulated charge points; real ones connect the same way.
# Each container mounts the CA and its own certificate and key, read-only, and nothing else (the CSMS also its
# wss:// certificate and charge point registry, the simulator the OCPP CA and its emulated charge points'
# credentials). The CA keys stay in deploy/certs-ca/, which no container mounts.
# The system of record is PostgreSQL (services.records; not published on the host, password authentication):
# the CSMS and the agent reach it by URL with libpq's PGPASSFILE, and migrate it at start. The simulator keeps
# its replay's progress in a volume, so that a restarted simulator resumes the day.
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
    user: "10001:10001"  # the owner of the keys (--owner), whatever user the image defaults to
    # zenoh-router.json5 is written by `python -m services.router --write-compose-config` (mTLS, services.acl).
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router.json5:/etc/zenoh/router.json5:ro
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/router.pem:/certs/router.pem:ro
      - ./certs/router.key:/certs/router.key:ro
    ports:
      - "127.0.0.1:7447:7447"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/local/router"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  router2:
    # The mesh's second router (zenoh-router-2.json5: connects to router over mutual TLS with the router_link
    # certificate; the access control on both). The agent and the simulator connect here first, the feed and the
    # CSMS to router: each falls back to the other router when its own is gone.
    image: eclipse/zenoh:1.10.2
    user: "10001:10001"
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh-router-2.json5:/etc/zenoh/router.json5:ro
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/router.pem:/certs/router.pem:ro
      - ./certs/router.key:/certs/router.key:ro
      - ./certs/router_link.pem:/certs/router_link.pem:ro
      - ./certs/router_link.key:/certs/router_link.key:ro
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/local/router"]
      interval: 5s
      timeout: 3s
      retries: 10
    depends_on:
      router:
        condition: service_healthy
    restart: unless-stopped

  postgres:
    image: postgres:17.6
    user: "10001:10001"  # owns deploy/records/ (--owner), as every service's secrets
    environment:
      POSTGRES_USER: cpo
      POSTGRES_DB: records
      POSTGRES_PASSWORD_FILE: /run/records/password
      POSTGRES_INITDB_ARGS: --auth-host=scram-sha-256
      PGDATA: /var/lib/postgresql/data/pgdata
    volumes:
      - ./records/password:/run/records/password:ro
      - ./records/data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "cpo", "-d", "records", "-h", "127.0.0.1"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  dso_feed:
    <<: *service
    command: ["python", "-m", "dso_feed"]
    environment:
      DSO_FEED_ROUTER: tls/router:7447,tls/router2:7447  # the nearest first, the other as fall-back
      DSO_FEED_CERTS: /certs
      DSO_FEED_FEEDER: 34bus
      DSO_FEED_SITE: site1
      DSO_FEED_CHARGERS: "150"
      DSO_FEED_SEED: "1"
      DSO_FEED_SCENARIO_INDEX: "1"  # the day the demo replays (stack.launch --scenario-index)
      DSO_FEED_METRICS_HOST: 0.0.0.0  # reachable by prometheus on the stack's network, not published
      DSO_FEED_METRICS_PORT: "9101"
    volumes:
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/dso_feed.pem:/certs/dso_feed.pem:ro
      - ./certs/dso_feed.key:/certs/dso_feed.key:ro
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "--token", "alive/site1/dso_feed", "--router", "tls/router:7447",
             "--certs", "/certs", "--identity", "dso_feed"]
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
      CPO_AGENT_ROUTER: tls/router2:7447,tls/router:7447
      CPO_AGENT_CERTS: /certs
      CPO_AGENT_FEEDER: 34bus
      CPO_AGENT_SITE: site1
      CPO_AGENT_CHARGERS: "150"
      CPO_AGENT_POLICY: pi_td3
      CPO_AGENT_HTTP_HOST: 0.0.0.0
      CPO_AGENT_HTTP_PORT: "8000"
      CPO_AGENT_FEED_TIMEOUT_S: "30"
      CPO_AGENT_CHARGERS_VIA: ocpp
      CPO_AGENT_DATABASE_URL: postgresql+psycopg://cpo@postgres:5432/records
      CPO_AGENT_SPOOL_DIR: /tmp/cpo_agent_spool  # survives a restart of the process in its container
      CPO_AGENT_API_TOKENS: /run/api/tokens.json  # hashed bearer tokens (python -m cpo_agent.service.auth)
      CPO_AGENT_HTTP_ALLOWED_HOSTS: 127.0.0.1,localhost,cpo_agent  # cpo_agent: Prometheus scrapes by that name
      PGPASSFILE: /run/records/pgpass  # libpq's: the password, never in the URL or the environment
    volumes:
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/cpo_agent.pem:/certs/cpo_agent.pem:ro
      - ./certs/cpo_agent.key:/certs/cpo_agent.key:ro
      - ./certs/cpo_agent_https.pem:/certs/cpo_agent_https.pem:ro  # the API over HTTPS: it listens beyond loopback
      - ./certs/cpo_agent_https.key:/certs/cpo_agent_https.key:ro
      - ./records/pgpass:/run/records/pgpass:ro
      - ./api/tokens.json:/run/api/tokens.json:ro
    ports:
      - "127.0.0.1:8000:8000"
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "--http", "https://127.0.0.1:8000/health", "--certs", "/certs"]
      interval: 10s
      timeout: 8s
      retries: 10
      start_period: 30s
    depends_on:
      dso_feed:
        condition: service_healthy
      router2:
        condition: service_healthy
      postgres:
        condition: service_healthy

  csms:
    <<: *service
    command: ["python", "-m", "cpo_agent.csms"]
    environment:
      CSMS_ROUTER: tls/router:7447,tls/router2:7447
      CSMS_CERTS: /certs
      CSMS_FEEDER: 34bus
      CSMS_SITE: site1
      CSMS_CHARGERS: "150"
      CSMS_REGISTRY: /charge_points/registry.json
      CSMS_ID_TOKENS: /charge_points/id_tokens.json
      CSMS_CSMS_HOST: 0.0.0.0
      CSMS_CSMS_PORT: "9000"
      CSMS_STEP_SECONDS: "900"
      CSMS_METRICS_HOST: 0.0.0.0
      CSMS_METRICS_PORT: "9103"
      CSMS_DATABASE_URL: postgresql+psycopg://cpo@postgres:5432/records
      PGPASSFILE: /run/records/pgpass
    volumes:
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/csms.pem:/certs/csms.pem:ro
      - ./certs/csms.key:/certs/csms.key:ro
      - ./certs/csms_wss.pem:/certs/csms_wss.pem:ro  # the wss:// server certificate, under the OCPP CA
      - ./certs/csms_wss.key:/certs/csms_wss.key:ro
      - ./charge_points/registry.json:/charge_points/registry.json:ro
      - ./charge_points/id_tokens.json:/charge_points/id_tokens.json:ro
      - ./records/pgpass:/run/records/pgpass:ro
    ports:
      - "127.0.0.1:9000:9000"
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "--token", "alive/site1/csms", "--router", "tls/router:7447",
             "--certs", "/certs", "--identity", "csms"]
      interval: 10s
      timeout: 8s
      retries: 10
      start_period: 20s
    depends_on:
      cpo_agent:
        condition: service_healthy
      postgres:
        condition: service_healthy

  simulator:
    <<: *service
    command: ["python", "-m", "simulator.service"]
    environment:
      SIM_ROUTER: tls/router2:7447,tls/router:7447
      SIM_CERTS: /certs
      SIM_FEEDER: 34bus
      SIM_SITE: site1
      SIM_CHARGERS: "150"
      SIM_SEED: "1"
      SIM_SCENARIO_INDEX: "1"
      SIM_STEP_SECONDS: "900"
      SIM_DAYS: "0"
      SIM_SETPOINT_TIMEOUT_S: "60"
      SIM_METRICS_HOST: 0.0.0.0
      SIM_METRICS_PORT: "9102"
      SIM_CHARGERS_VIA: ocpp
      SIM_CSMS_URL: wss://csms:9000/ocpp
      SIM_CHARGE_POINTS: /charge_points/site.json
      SIM_STATE_FILE: /state/simulator_state.json
    volumes:
      - simulator_state:/state  # the replay's progress: a restarted simulator resumes the day
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/simulator.pem:/certs/simulator.pem:ro
      - ./certs/simulator.key:/certs/simulator.key:ro
      - ./certs/ocpp_ca.pem:/certs/ocpp_ca.pem:ro  # what its emulated charge points trust for wss://
      - ./charge_points/site.json:/charge_points/site.json:ro
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "--token", "alive/site1/simulator", "--router", "tls/router:7447",
             "--certs", "/certs", "--identity", "simulator"]
      interval: 10s
      timeout: 8s
      retries: 10
      start_period: 20s
    depends_on:
      csms:
        condition: service_healthy

  vtn:
    # The DSO's OpenADR 3 VTN (Grid-Aware Charging 2.2), in the "openadr" profile: the DSO sends limits instead of
    # its network. Its certificate is under the DSO's own CA, and its clients (hashed secrets) and its database are
    # its own: python -m stack.openadr --out deploy/openadr --owner 10001:10001 writes them (and ven.json, the
    # CPO's credentials). Run with: docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.openadr.yml
    # --profile openadr up
    <<: *service
    profiles: ["openadr"]
    command: ["python", "-m", "dso_feed.vtn"]
    environment:
      VTN_HOST: 0.0.0.0  # reachable by the agent on the stack's network (HTTPS)
      VTN_PORT: "8443"
      VTN_TLS_CERT: /openadr/vtn_https.pem
      VTN_TLS_KEY: /openadr/vtn_https.key
      VTN_CLIENTS: /openadr/vtn_clients.json
      VTN_DATABASE_URL: sqlite:////var/lib/vtn/vtn.sqlite
    volumes:
      - ./openadr/ca.pem:/certs/ca.pem:ro
      - ./openadr/vtn_https.pem:/openadr/vtn_https.pem:ro
      - ./openadr/vtn_https.key:/openadr/vtn_https.key:ro
      - ./openadr/vtn_clients.json:/openadr/vtn_clients.json:ro
      - vtn_state:/var/lib/vtn
    ports:
      - "127.0.0.1:8443:8443"
    healthcheck:
      test: ["CMD", "python", "-m", "services.health", "--http", "https://127.0.0.1:8443/auth/server", "--certs",
             "/certs"]
      interval: 10s
      timeout: 8s
      retries: 10
      start_period: 20s

  prometheus:
    image: prom/prometheus:v3.5.0
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--web.listen-address=0.0.0.0:9090"]
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./certs/ca.pem:/etc/prometheus/ca.pem:ro  # the agent's API is HTTPS under the deployment CA
      - ./api/viewer.token:/etc/prometheus/viewer.token:ro  # and its /metrics needs a token from another host
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      cpo_agent:
        condition: service_healthy
    restart: unless-stopped

volumes:
  simulator_state:  # created from the image's /state, owned by its user
  vtn_state:  # the DSO's VTN database (programs, events, VENs, reports, subscriptions)
