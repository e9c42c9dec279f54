# One image for every service (DSO feed, agent, CSMS gateway, simulator); each container runs its own `python -m ...` (see docker-compose.yml).
FROM python:3.11.7-slim
WORKDIR /app
ENV PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1
COPY pyproject.toml README.md ./
COPY simulator simulator
COPY dso_feed dso_feed
COPY cpo_agent cpo_agent
COPY services services
COPY benchmarks benchmarks
# The CPU wheel of torch, never the multi-GB CUDA build.
RUN pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu torch==2.13.0 \
    && pip install --no-cache-dir .
# A fixed uid (services.ownership.CONTAINER_UID): the host issues keys and credentials for it with --owner.
RUN groupadd --gid 10001 stack && useradd --uid 10001 --gid 10001 --create-home stack \
    && mkdir /state && chown stack:stack /state
# /state: the simulator's replay progress (a named volume in docker-compose.yml takes its owner from here).
USER stack
