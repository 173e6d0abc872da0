# A paravol cluster as a Docker swarm stack: one coordinator and three
# worker replicas on an overlay network. Build the images first
# (deploy/docker/build.sh; on a multi-node swarm push them to a registry
# every node reaches and change `image:`), then
#
#   docker swarm init                                   # once, if no swarm
#   deploy/docker/pki.sh /etc/paravol/stack-pki         # certificates (as root)
#   PARAVOL_PKI=/etc/paravol/stack-pki docker stack deploy -c deploy/docker/stack.yaml paravol
#   paravol workers --coordinator https://127.0.0.1:7700 --ca /etc/paravol/stack-pki/user/ca.pem \
#       --cert /etc/paravol/stack-pki/user/user.pem --key /etc/paravol/stack-pki/user/user.key
#   docker stack rm paravol
#
# deploy/docker/stack.sh does all of this and checks a job end to end.
#
# Differences from compose.yaml: the workers are one service with replicas
# (`docker service scale paravol_worker=N`); each replica advertises its
# task's name ({{.Task.Name}}, which the swarm's DNS resolves on the overlay
# network) for gRPC and QUIC, so no fixed addresses are needed; health checks
# come from the images (`paravol health` against the container's own port):
# a worker is healthy only once it is registered, and the swarm replaces a
# task that stays unhealthy. The coordinator is published on port
# PARAVOL_PUBLISH (default 7700) of the node it runs on (host mode; the
# services use DNS round robin, no virtual IPs).
#
# Mutual TLS on every link. The certificates come from deploy/docker/pki.sh
# (`paravol cert` on the host; PARAVOL_PKI names its directory) and reach
# the tasks as swarm secrets, readable by uid 65534 alone: the coordinator
# gets the CA, the CA key, its certificate (named "coordinator", the
# service name the workers dial, and 127.0.0.1) and the join token; a
# worker gets only the CA and the join token, joins with it on its first
# start and keeps the certificate it is given. Each replica's name is
# worker-<slot>, which is also its host name, so its health check dials
# itself by the name in its certificate.

version: "3.8"

services:
  coordinator:
    image: paravol-coordinator:${PARAVOL_TAG:-latest}
    environment:
      PARAVOL_LISTEN: 0.0.0.0:7700
      PARAVOL_CA_FILE: /run/secrets/paravol_ca
      PARAVOL_CA_KEY_FILE: /run/secrets/paravol_ca_key
      PARAVOL_CERT_FILE: /run/secrets/paravol_coordinator_cert
      PARAVOL_KEY_FILE: /run/secrets/paravol_coordinator_key
      PARAVOL_JOIN_TOKEN_FILE: /run/secrets/paravol_join_token
      PARAVOL_TOKEN_FILE: /run/secrets/paravol_token
      PARAVOL_READ_TOKEN_FILE: /run/secrets/paravol_read_token
      # The HEALTHCHECK asks https://127.0.0.1:7700 against the CA.
      PARAVOL_CA: /run/secrets/paravol_ca
      PARAVOL_STATE_DIR: /var/lib/paravol
      PARAVOL_DATA_ROOT: /srv/paravol/data
      PARAVOL_LEASE_MS: "3000"
      PARAVOL_LOG: info
      PARAVOL_LOG_FORMAT: ${PARAVOL_LOG_FORMAT:-text}
    volumes:
      - coordinator-state:/var/lib/paravol
    ports:
      - target: 7700
        published: ${PARAVOL_PUBLISH:-7700}
        protocol: tcp
        # Published on the node that runs the coordinator (the job store
        # pins it to a manager), not through the routing mesh: with
        # `endpoint_mode: dnsrr` below, no virtual IP (IPVS) is needed,
        # which some hosts lack (on this development machine the VIP gave
        # "No route to host").
        mode: host
    secrets:
      - { source: paravol_ca, uid: "65534", gid: "65534", mode: 0444 }
      - { source: paravol_ca_key, uid: "65534", gid: "65534", mode: 0400 }
      - { source: paravol_coordinator_cert, uid: "65534", gid: "65534", mode: 0444 }
      - { source: paravol_coordinator_key, uid: "65534", gid: "65534", mode: 0400 }
      - { source: paravol_join_token, uid: "65534", gid: "65534", mode: 0400 }
      - { source: paravol_token, uid: "65534", gid: "65534", mode: 0400 }
      - { source: paravol_read_token, uid: "65534", gid: "65534", mode: 0400 }
    networks:
      - cluster
    stop_grace_period: 20s
    deploy:
      endpoint_mode: dnsrr
      replicas: 1
      # The job store is SQLite in a local volume: one coordinator, kept on
      # a manager so it comes back on the same node (and volume).
      placement:
        constraints:
          - node.role == manager
      restart_policy:
        condition: on-failure
        delay: 2s

  worker:
    image: paravol-worker:${PARAVOL_TAG:-latest}
    hostname: "worker-{{.Task.Slot}}"
    environment:
      PARAVOL_COORDINATOR: https://coordinator:7700
      PARAVOL_CA_FILE: /run/secrets/paravol_ca
      PARAVOL_JOIN_TOKEN_FILE: /run/secrets/paravol_join_token
      PARAVOL_LISTEN_GRPC: 0.0.0.0:7701
      PARAVOL_LISTEN_QUIC: 0.0.0.0:7702
      PARAVOL_ADVERTISE_GRPC: "{{.Task.Name}}:7701"
      PARAVOL_ADVERTISE_QUIC: "{{.Task.Name}}:7702"
      PARAVOL_NAME: "worker-{{.Task.Slot}}"
      PARAVOL_HEARTBEAT_MS: "500"
      PARAVOL_DRAIN_MS: "2000"
      PARAVOL_DRAIN_TIMEOUT_MS: "30000"
      PARAVOL_LOG: info
      PARAVOL_LOG_FORMAT: ${PARAVOL_LOG_FORMAT:-text}
      # The HEALTHCHECK: TLS to itself by its certificate's name, with the
      # certificate it got by joining.
      PARAVOL_HEALTH_ADDR: "worker-{{.Task.Slot}}:7701"
      PARAVOL_CA: /run/secrets/paravol_ca
      PARAVOL_CERT: /var/lib/paravol-worker/paravol-worker-state/worker.pem
      PARAVOL_KEY: /var/lib/paravol-worker/paravol-worker-state/worker.key
    secrets:
      - { source: paravol_ca, uid: "65534", gid: "65534", mode: 0444 }
      - { source: paravol_join_token, uid: "65534", gid: "65534", mode: 0400 }
    networks:
      - cluster
    # Longer than PARAVOL_DRAIN_TIMEOUT_MS: on SIGTERM the worker drains
    # (finishes its epoch until the coordinator releases it), then leaves.
    stop_grace_period: 40s
    deploy:
      endpoint_mode: dnsrr
      replicas: 3
      restart_policy:
        condition: on-failure
        delay: 2s
      update_config:
        parallelism: 1
        order: stop-first

networks:
  cluster:
    driver: overlay
    attachable: true

volumes:
  coordinator-state:

secrets:
  paravol_ca:
    file: ${PARAVOL_PKI:-./pki}/coordinator/ca.pem
  paravol_ca_key:
    file: ${PARAVOL_PKI:-./pki}/coordinator/ca.key
  paravol_coordinator_cert:
    file: ${PARAVOL_PKI:-./pki}/coordinator/coordinator.pem
  paravol_coordinator_key:
    file: ${PARAVOL_PKI:-./pki}/coordinator/coordinator.key
  paravol_join_token:
    file: ${PARAVOL_PKI:-./pki}/coordinator/join_token
  paravol_token:
    file: ${PARAVOL_PKI:-./pki}/coordinator/token
  paravol_read_token:
    file: ${PARAVOL_PKI:-./pki}/coordinator/read_token
