# A paravol cluster in containers: one coordinator and three workers on a
# user network. Build the images first (deploy/docker/build.sh), then
#
#   docker-compose -f deploy/docker/compose.yaml up -d      # Compose v1
#   docker compose -f deploy/docker/compose.yaml up -d      # Compose v2
#   paravol workers --coordinator http://$(docker-compose -f deploy/docker/compose.yaml port coordinator 7700)
#
# Each worker advertises its container name for gRPC (peers dial
# http://<name>:7701 and Docker's DNS resolves it) and its fixed address on
# the network for QUIC (a host name would resolve too; fixed addresses keep
# QUIC independent of DNS). The fixed subnet: PARAVOL_SUBNET (the first three
# octets, default 172.30.77) moves it if it clashes with a local network.
# PARAVOL_CLUSTER (default "paravol") prefixes the container names so that
# two clusters can run side by side under different project names.
#
# Links are plain text (PARAVOL_INSECURE with PARAVOL_ALLOW_INSECURE_REMOTE,
# which the daemons require off loopback): the private bridge network is the
# trust boundary and only loopback reaches the published port. Certificates
# from `paravol cert` are not mounted here yet; across real hosts use the
# TLS procedure of docs/deploy.md.
#
# The coordinator's gRPC API is published on loopback only, on a free port
# (PARAVOL_PUBLISH=7700 pins it); nothing else leaves the network.

version: "3.8"

x-worker: &worker
  image: paravol-worker:latest
  depends_on:
    - coordinator
  environment: &worker-env
    PARAVOL_COORDINATOR: http://${PARAVOL_CLUSTER:-paravol}-coordinator:7700
    PARAVOL_LISTEN_GRPC: 0.0.0.0:7701
    PARAVOL_INSECURE: "true"
    PARAVOL_ALLOW_INSECURE_REMOTE: "true"
    PARAVOL_LISTEN_QUIC: 0.0.0.0:7702
    PARAVOL_HEARTBEAT_MS: "500"
    PARAVOL_DRAIN_MS: "2000"
    PARAVOL_LOG: info
  # Longer than PARAVOL_DRAIN_MS: `docker stop` sends SIGTERM (the worker
  # leaves the cluster and exits), waits this long, then SIGKILL.
  stop_grace_period: 10s
  restart: "no"

services:
  coordinator:
    image: paravol-coordinator:latest
    container_name: ${PARAVOL_CLUSTER:-paravol}-coordinator
    hostname: ${PARAVOL_CLUSTER:-paravol}-coordinator
    environment:
      PARAVOL_LISTEN: 0.0.0.0:7700
      # Plain text on the private network (see the note at the top).
      PARAVOL_INSECURE: "true"
      PARAVOL_ALLOW_INSECURE_REMOTE: "true"
      PARAVOL_STATE_DIR: /var/lib/paravol
      PARAVOL_DATA_ROOT: /srv/paravol/data
      PARAVOL_LEASE_MS: "3000"
      PARAVOL_LOG: info
    volumes:
      - coordinator-state:/var/lib/paravol
    ports:
      - "127.0.0.1:${PARAVOL_PUBLISH:-}:7700"
    # Open streams (worker assignments) end when their leases lapse.
    stop_grace_period: 20s
    networks:
      cluster:
        ipv4_address: ${PARAVOL_SUBNET:-172.30.77}.10

  worker1:
    <<: *worker
    container_name: ${PARAVOL_CLUSTER:-paravol}-worker1
    hostname: ${PARAVOL_CLUSTER:-paravol}-worker1
    environment:
      <<: *worker-env
      PARAVOL_NAME: ${PARAVOL_CLUSTER:-paravol}-worker1
      PARAVOL_ADVERTISE_GRPC: ${PARAVOL_CLUSTER:-paravol}-worker1:7701
      PARAVOL_ADVERTISE_QUIC: ${PARAVOL_SUBNET:-172.30.77}.11:7702
    networks:
      cluster:
        ipv4_address: ${PARAVOL_SUBNET:-172.30.77}.11

  worker2:
    <<: *worker
    container_name: ${PARAVOL_CLUSTER:-paravol}-worker2
    hostname: ${PARAVOL_CLUSTER:-paravol}-worker2
    environment:
      <<: *worker-env
      PARAVOL_NAME: ${PARAVOL_CLUSTER:-paravol}-worker2
      PARAVOL_ADVERTISE_GRPC: ${PARAVOL_CLUSTER:-paravol}-worker2:7701
      PARAVOL_ADVERTISE_QUIC: ${PARAVOL_SUBNET:-172.30.77}.12:7702
    networks:
      cluster:
        ipv4_address: ${PARAVOL_SUBNET:-172.30.77}.12

  worker3:
    <<: *worker
    container_name: ${PARAVOL_CLUSTER:-paravol}-worker3
    hostname: ${PARAVOL_CLUSTER:-paravol}-worker3
    environment:
      <<: *worker-env
      PARAVOL_NAME: ${PARAVOL_CLUSTER:-paravol}-worker3
      PARAVOL_ADVERTISE_GRPC: ${PARAVOL_CLUSTER:-paravol}-worker3:7701
      PARAVOL_ADVERTISE_QUIC: ${PARAVOL_SUBNET:-172.30.77}.13:7702
    networks:
      cluster:
        ipv4_address: ${PARAVOL_SUBNET:-172.30.77}.13

networks:
  cluster:
    driver: bridge
    ipam:
      config:
        - subnet: ${PARAVOL_SUBNET:-172.30.77}.0/24

volumes:
  coordinator-state:
