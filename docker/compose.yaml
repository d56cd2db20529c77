# The pose service and the simulated UR5 demo as its client, next to each other:
#
#   docker compose -f docker/compose.yaml up --build --abort-on-container-exit
#   docker compose -f docker/compose.yaml cp demo:/out ./demo-out      # report.json and pictures
#
# The demo is its own image (target `demo` of docker/Dockerfile: the serving environment plus the `sim`
# extra and the SDK), so the service image stays free of pybullet and OMPL; it talks to the service by its
# compose name over HTTP and starts only once the service reports ready. Without the demo:
#   docker compose -f docker/compose.yaml up slprnet
name: slprnet

services:
  slprnet:
    image: slprnet:0.1.0
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: runtime
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    ports:
      - "${SLPRNET_HTTP_PUBLISH:-8000}:8000"
      - "${SLPRNET_GRPC_PUBLISH:-50051}:50051"
    environment:
      # Keep the thread settings equal to the CPU limit below (the container sees every host core).
      SLPRNET_INTRA_OP_THREADS: "2"
      SLPRNET_MAX_CONCURRENT: "2"
      OMP_NUM_THREADS: "2"
      SLPRNET_API_KEY: ${SLPRNET_API_KEY:-}
      # Serve your own model instead of the shipped one: mount it and point at it, e.g.
      #   SLPRNET_MODEL_PATH: /models/my_model.onnx      (with the volume below)
      # TLS on both ports (the healthcheck then probes over HTTPS), with the certificate mounted below:
      #   SLPRNET_TLS_CERT: /tls/server.pem
      #   SLPRNET_TLS_KEY: /tls/server.key
    # volumes:
    #   - ./models:/models:ro
    #   - ./tls:/tls:ro
    read_only: true
    tmpfs:
      - /tmp
    cpus: 2
    mem_limit: 2g
    stop_grace_period: 40s
    healthcheck:
      # Ready (model warmed up), not only alive: the demo waits for this.
      test: ["CMD", "python", "/opt/slprnet/healthcheck.py", "/readyz"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 120s
    restart: unless-stopped

  demo:
    image: slprnet-demo:0.1.0
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: demo
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    command:
      - slprnet
      - demo
      - --server
      - http://slprnet:8000
      - --picks
      - "${DEMO_PICKS:-5}"
      - --seed
      - "${DEMO_SEED:-0}"
      - --out
      - /out
    environment:
      SLPRNET_API_KEY: ${SLPRNET_API_KEY:-}
      OMP_NUM_THREADS: "1"
    volumes:
      - demo-out:/out
    depends_on:
      slprnet:
        condition: service_healthy
    restart: "no"

volumes:
  demo-out:
