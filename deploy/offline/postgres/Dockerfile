# PostgreSQL 15 from Debian's package, in place of the postgres:15 image where Docker Hub cannot be reached.
# It takes the same POSTGRES_USER / POSTGRES_PASSWORD / POSTGRES_DB and keeps its data in the same folder.
ARG BASE_IMAGE
FROM ${BASE_IMAGE}
# The package's own cluster (/var/lib/postgresql/15/main) is not used: the data lives in the pgdata volume.
RUN rm -rf /var/lib/postgresql/15 /etc/postgresql/15 \
    && install -d -o postgres -g postgres -m 0700 /var/lib/postgresql/data \
    && install -d -o postgres -g postgres /var/run/postgresql
COPY entrypoint.sh /usr/local/bin/postgres-entrypoint
ENV PATH=/usr/lib/postgresql/15/bin:$PATH \
    PGDATA=/var/lib/postgresql/data
USER postgres
STOPSIGNAL SIGINT
ENTRYPOINT ["postgres-entrypoint"]
