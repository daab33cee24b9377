#!/usr/bin/env bash
# Local PostgreSQL server for the distributed Optuna sweep test (tests/test_sweep.py).
#
# Installs Debian's `postgresql` package if missing (needs root and network access to the Debian mirrors),
# starts the first cluster (creating one if there is none), and creates the role and database `optuna`
# (password `optuna`) reachable on 127.0.0.1. Prints the database URL on stdout (SQLAlchemy form with the
# psycopg2 driver named: SQLAlchemy 2.1 maps a bare postgresql:// to psycopg 3); when sourced, also exports it
# as SB3_DBD_TEST_POSTGRES_URL:
#
#   source .ci/postgres.sh                                  # in CI (.ci/run)
#   export SB3_DBD_TEST_POSTGRES_URL="$(bash .ci/postgres.sh)"
#
# Settings (environment): SB3_DBD_PG_USER, SB3_DBD_PG_PASSWORD, SB3_DBD_PG_DB (default optuna), SB3_DBD_PG_PORT
# (default: the cluster's port). Safe to run repeatedly. Written to be sourced: it never calls `exit` and does
# not change the caller's shell options; on failure it returns non-zero with a message on stderr.

_sb3_dbd_pg_log() { echo "[postgres.sh] $*" >&2; }

_sb3_dbd_pg_as_postgres() {
    if [ "$(id -u)" -eq 0 ]; then
        runuser -u postgres -- "$@"
    else
        sudo -n -u postgres -- "$@"
    fi
}

_sb3_dbd_pg_install() {
    if command -v pg_lsclusters >/dev/null 2>&1 && [ -n "$(ls /usr/lib/postgresql 2>/dev/null)" ]; then
        return 0
    fi
    _sb3_dbd_pg_log "installing postgresql with apt-get"
    local sudo_cmd=""
    [ "$(id -u)" -eq 0 ] || sudo_cmd="sudo -n"
    $sudo_cmd apt-get update -qq >&2 || return 1
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq postgresql >&2 || return 1
}

_sb3_dbd_pg_start() {
    # First cluster of `pg_lsclusters`: "<version> <name> <port> <status> ...".
    local cluster
    cluster="$(pg_lsclusters -h 2>/dev/null | head -n 1)"
    if [ -z "$cluster" ]; then
        local version
        version="$(ls /usr/lib/postgresql | sort -V | tail -n 1)"
        _sb3_dbd_pg_log "creating cluster $version/main"
        pg_createcluster "$version" main >&2 || return 1
        cluster="$(pg_lsclusters -h | head -n 1)"
    fi
    read -r _SB3_DBD_PG_VERSION _SB3_DBD_PG_CLUSTER _SB3_DBD_PG_CLUSTER_PORT _SB3_DBD_PG_STATUS _ <<<"$cluster"
    if [ "$_SB3_DBD_PG_STATUS" != "online" ]; then
        _sb3_dbd_pg_log "starting cluster $_SB3_DBD_PG_VERSION/$_SB3_DBD_PG_CLUSTER (port $_SB3_DBD_PG_CLUSTER_PORT)"
        pg_ctlcluster "$_SB3_DBD_PG_VERSION" "$_SB3_DBD_PG_CLUSTER" start >&2 || return 1
    fi
}

_sb3_dbd_pg_setup() {
    local user="${SB3_DBD_PG_USER:-optuna}" password="${SB3_DBD_PG_PASSWORD:-optuna}" db="${SB3_DBD_PG_DB:-optuna}"
    _sb3_dbd_pg_install || { _sb3_dbd_pg_log "could not install postgresql"; return 1; }
    _sb3_dbd_pg_start || { _sb3_dbd_pg_log "could not start the PostgreSQL cluster"; return 1; }
    local port="${SB3_DBD_PG_PORT:-$_SB3_DBD_PG_CLUSTER_PORT}"
    local psql=(psql -X -q -v ON_ERROR_STOP=1 -p "$port" -d postgres)
    local tries=0
    until _sb3_dbd_pg_as_postgres "${psql[@]}" -c "SELECT 1" >/dev/null 2>&1; do
        tries=$((tries + 1))
        if [ "$tries" -ge 30 ]; then
            _sb3_dbd_pg_log "the server does not accept connections on port $port"
            return 1
        fi
        sleep 1
    done
    # Idempotent role and database creation (password always reset to the configured one).
    _sb3_dbd_pg_as_postgres "${psql[@]}" >&2 <<SQL || { _sb3_dbd_pg_log "could not create role/database"; return 1; }
SELECT format('CREATE ROLE %I LOGIN', '$user') WHERE NOT EXISTS (SELECT FROM pg_roles WHERE rolname = '$user') \gexec
ALTER ROLE "$user" WITH LOGIN PASSWORD '$password';
SELECT format('CREATE DATABASE %I OWNER %I', '$db', '$user') WHERE NOT EXISTS (SELECT FROM pg_database WHERE datname = '$db') \gexec
SQL
    # Debian's default pg_hba.conf accepts password logins on 127.0.0.1; check it with the new role.
    if ! PGPASSWORD="$password" psql -X -q -h 127.0.0.1 -p "$port" -U "$user" -d "$db" -c "SELECT 1" >/dev/null 2>&1; then
        _sb3_dbd_pg_log "password login as $user on 127.0.0.1:$port failed (check pg_hba.conf / listen_addresses)"
        return 1
    fi
    SB3_DBD_TEST_POSTGRES_URL="postgresql+psycopg2://$user:$password@127.0.0.1:$port/$db"
    export SB3_DBD_TEST_POSTGRES_URL
    _sb3_dbd_pg_log "ready: SB3_DBD_TEST_POSTGRES_URL=$SB3_DBD_TEST_POSTGRES_URL"
    echo "$SB3_DBD_TEST_POSTGRES_URL"
}

_sb3_dbd_pg_setup
