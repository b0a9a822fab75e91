# Read by `docker compose up` together with docker-compose.yml (unless -f names the files):
# the router's port on the host, loopback only unless TGS_BIND says otherwise
# (e.g. TGS_BIND=0.0.0.0 for actors on other machines: then use docker-compose.secure.yml too).
services:
  zenoh:
    ports:
      - "${TGS_BIND:-127.0.0.1}:7447:7447"
