# Prometheus for the compose stack (deploy/docker-compose.yml): scrapes every service's /metrics over the
# stack's own network; nothing here is published beyond the host's loopback.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: cpo_agent
    scheme: https  # the agent's API listens beyond loopback, so over TLS only (cpo_agent_https)
    tls_config:
      ca_file: /etc/prometheus/ca.pem
    authorization:  # /metrics beyond loopback needs a token: a viewer's (deploy/README.md)
      type: Bearer
      credentials_file: /etc/prometheus/viewer.token
    static_configs:
      - targets: ["cpo_agent:8000"]
  - job_name: dso_feed
    static_configs:
      - targets: ["dso_feed:9101"]
  - job_name: simulator
    static_configs:
      - targets: ["simulator:9102"]
  - job_name: csms
    static_configs:
      - targets: ["csms:9103"]
