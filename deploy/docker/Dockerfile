# paravol images, built FROM scratch: no base image is pulled. The build
# context is the directory deploy/docker/build.sh assembles: rootfs/ holds the
# release binary, the shared libraries `ldd` lists for it and the dynamic
# loader, at the paths the binary expects, plus an nsswitch.conf; state/
# holds the empty directories the unprivileged user writes (/tmp and the
# state directories).
#
#   stage `paravol`      the binary alone; runs any subcommand (CLI use)
#   stage `coordinator`  `paravol coordinator`, gRPC API on TCP 7700
#   stage `worker`       `paravol worker`, cells on TCP 7701 (gRPC) and UDP 7702 (QUIC)
#   stage `probe`        the binary plus `rogue`, a hostile client without a
#                        certificate (deploy/docker/faults.sh; build.sh --probe)
#
# Health: each daemon stage has a HEALTHCHECK that runs `paravol health`
# (the gRPC health service) against its own port, PARAVOL_HEALTH_ADDR; move
# that variable with the listen address. `docker ps` shows (healthy) once the
# coordinator serves, and a worker once it is registered.
#
# Settings come from PARAVOL_* variables (override them with `-e` or in
# compose.yaml), or mount a TOML file and pass `--config FILE`.

FROM scratch AS paravol
COPY rootfs/ /
COPY --chown=65534:65534 state/ /
# Unprivileged (nobody:nogroup); the state directories are theirs.
USER 65534:65534
ENV PARAVOL_LOG=info
ENTRYPOINT ["/usr/local/bin/paravol"]
CMD ["--help"]

FROM paravol AS coordinator
ENV PARAVOL_LISTEN=0.0.0.0:7700 \
    PARAVOL_STATE_DIR=/var/lib/paravol \
    PARAVOL_DATA_ROOT=/srv/paravol/data
WORKDIR /var/lib/paravol
EXPOSE 7700/tcp
ENV PARAVOL_HEALTH_ADDR=127.0.0.1:7700
HEALTHCHECK --interval=5s --timeout=4s --start-period=10s --retries=3 \
    CMD ["/usr/local/bin/paravol", "health", "--timeout", "3"]
# The job database and the jobs' frames: keep them in a volume so a
# restarted container resumes its jobs.
VOLUME ["/var/lib/paravol"]
STOPSIGNAL SIGTERM
CMD ["coordinator"]

FROM paravol AS worker
# Advertised addresses are per container (see compose.yaml): peers must be
# able to reach them. advertise_quic must be a literal IP:port.
ENV PARAVOL_COORDINATOR=http://coordinator:7700 \
    PARAVOL_LISTEN_GRPC=0.0.0.0:7701 \
    PARAVOL_LISTEN_QUIC=0.0.0.0:7702 \
    PARAVOL_DATA_ROOT=/srv/paravol/data
WORKDIR /var/lib/paravol-worker
EXPOSE 7701/tcp 7702/udp
# The worker's health service shares the gRPC cell service's port; it says
# SERVING only while the worker is registered.
ENV PARAVOL_HEALTH_ADDR=127.0.0.1:7701
HEALTHCHECK --interval=5s --timeout=4s --start-period=20s --retries=3 \
    CMD ["/usr/local/bin/paravol", "health", "--timeout", "3"]
# SIGTERM: the worker drains (keeps its current epoch until the coordinator
# releases it at the job's next written frame, at most drain_timeout_ms,
# 30 s by default), leaves the cluster and exits 0; `docker stop -t` must
# allow longer than that.
STOPSIGNAL SIGTERM
CMD ["worker"]

# Last, so that building the other stages never needs it.
FROM paravol AS probe
COPY probe/ /
ENTRYPOINT ["/usr/local/bin/rogue"]
