# A paravol cluster in containers: one coordinator and three workers on a
# user network, with mutual TLS on every link. Build the images and the
# certificates first, then start it:
#
#   deploy/docker/build.sh
#   deploy/docker/pki.sh deploy/docker/pki --name paravol-coordinator   # as root
#   docker-compose -f deploy/docker/compose.yaml up -d      # Compose v1
#   docker compose -f deploy/docker/compose.yaml up -d      # Compose v2
#   paravol workers --coordinator https://$(docker-compose -f deploy/docker/compose.yaml port coordinator 7700) \
#       --ca deploy/docker/pki/user/ca.pem --cert deploy/docker/pki/user/user.pem --key deploy/docker/pki/user/user.key
#
# Certificates: pki.sh makes the cluster CA and the coordinator's
# certificate with `paravol cert` on the host, one directory per role; the
# coordinator mounts PARAVOL_PKI/coordinator (CA, CA key, its certificate,
# the join token), each worker PARAVOL_PKI/worker (the CA and the join
# token only): on its first start a worker joins with the token, gets a
# certificate signed by the coordinator and keeps it in its state
# directory. PARAVOL_PKI (default ./pki, next to this file) moves it; the
# coordinator's certificate must name ${PARAVOL_CLUSTER}-coordinator (the
# name the workers dial) and 127.0.0.1 (pki.sh adds that one).
#
# Each worker advertises its container name for gRPC (peers dial
# https://<name>:7701, Docker's DNS resolves it, and the peer must present
# the worker certificate of that name) and its fixed address on the
# network for QUIC. The fixed subnet: PARAVOL_SUBNET (the first three
# octets, default 172.30.77) moves it if it clashes with a local network.
# PARAVOL_CLUSTER (default "paravol") prefixes the container names so that
# two clusters can run side by side under different project names.
#
# The coordinator's gRPC API is published on loopback only, on a free port
# (PARAVOL_PUBLISH=7700 pins it); nothing else leaves the network.
#
# No plain-text variant is shipped: for a loopback experiment without
# certificates run the daemons on the host with --insecure.

version: "3.8"

x-worker: &worker
  image: paravol-worker:latest
  depends_on:
    - coordinator
  environment: &worker-env
    PARAVOL_COORDINATOR: https://${PARAVOL_CLUSTER:-paravol}-coordinator:7700
    PARAVOL_CA_FILE: /pki/ca.pem
    PARAVOL_JOIN_TOKEN_FILE: /pki/join_token
    PARAVOL_LISTEN_GRPC: 0.0.0.0:7701
    PARAVOL_LISTEN_QUIC: 0.0.0.0:7702
    PARAVOL_HEARTBEAT_MS: "500"
    PARAVOL_DRAIN_MS: "2000"
    PARAVOL_DRAIN_TIMEOUT_MS: "30000"
    PARAVOL_LOG: info
    # The HEALTHCHECK (`paravol health`) speaks TLS with the certificate
    # the worker got by joining (the cell port takes worker certificates).
    PARAVOL_CA: /pki/ca.pem
    PARAVOL_CERT: /var/lib/paravol-worker/paravol-worker-state/worker.pem
    PARAVOL_KEY: /var/lib/paravol-worker/paravol-worker-state/worker.key
  volumes:
    - ${PARAVOL_PKI:-./pki}/worker:/pki:ro
  # Longer than PARAVOL_DRAIN_TIMEOUT_MS: `docker stop` sends SIGTERM (the
  # worker drains: it finishes its epoch until released, then leaves),
  # waits this long, then SIGKILL.
  stop_grace_period: 40s
  restart: "no"

services:
  coordinator:
    image: paravol-coordinator:latest
    container_name: ${PARAVOL_CLUSTER:-paravol}-coordinator
    hostname: ${PARAVOL_CLUSTER:-paravol}-coordinator
    environment:
      PARAVOL_LISTEN: 0.0.0.0:7700
      PARAVOL_CA_FILE: /pki/ca.pem
      PARAVOL_CA_KEY_FILE: /pki/ca.key
      PARAVOL_CERT_FILE: /pki/coordinator.pem
      PARAVOL_KEY_FILE: /pki/coordinator.key
      PARAVOL_JOIN_TOKEN_FILE: /pki/join_token
      PARAVOL_TOKEN_FILE: /pki/token
      PARAVOL_READ_TOKEN_FILE: /pki/read_token
      # The HEALTHCHECK asks https://127.0.0.1:7700 against the CA.
      PARAVOL_CA: /pki/ca.pem
      PARAVOL_STATE_DIR: /var/lib/paravol
      PARAVOL_DATA_ROOT: /srv/paravol/data
      PARAVOL_LEASE_MS: "3000"
      PARAVOL_LOG: info
    volumes:
      - coordinator-state:/var/lib/paravol
      - ${PARAVOL_PKI:-./pki}/coordinator:/pki:ro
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
      PARAVOL_HEALTH_ADDR: ${PARAVOL_CLUSTER:-paravol}-worker1:7701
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
      PARAVOL_HEALTH_ADDR: ${PARAVOL_CLUSTER:-paravol}-worker2:7701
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
      PARAVOL_HEALTH_ADDR: ${PARAVOL_CLUSTER:-paravol}-worker3:7701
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
