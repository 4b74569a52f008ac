#!/bin/sh
# Writes the Redis ACL file from the passwords in the environment (the Secret
# twintune-redis), so that no password is in a ConfigMap or on a command line.
# Usage: render-acl.sh OUT_FILE
set -eu
out="$1"
for name in REDIS_TWINTUNE_PASSWORD REDIS_ADMIN_PASSWORD; do
    eval "value=\${$name:-}"
    case "$value" in
        "" | *[!A-Za-z0-9_-]*)
            echo "render-acl: $name must be set and only letters, digits, '-' and '_'" >&2
            exit 1 ;;
    esac
done
umask 077
# default: off, so every client names a user.
# twintune: the coordinator. Only keys under the default --key-prefix
# (twintune:), and only the commands the Redis store sends: strings, hashes
# (DEL only for a finished collection's samples),
# the campaign index (sorted set), history (stream), MULTI/EXEC pipelines and
# the fenced write script, the lease scripts (INCR, PEXPIRE) and the
# campaign-creation script.
# admin: operators (redis-cli, backups).
cat > "$out.tmp" <<ACL
user default off resetpass resetkeys resetchannels -@all
user twintune on #$(printf '%s' "$REDIS_TWINTUNE_PASSWORD" | sha256sum | cut -d' ' -f1) resetkeys ~twintune:* resetchannels -@all +ping +hello +select +client|setinfo +client|setname +get +set +incr +pexpire +mget +exists +hget +hset +hsetnx +hmset +hgetall +del +zadd +zrange +xadd +xrange +xlen +scan +multi +exec +discard +eval +evalsha +script|load +script|exists
user admin on #$(printf '%s' "$REDIS_ADMIN_PASSWORD" | sha256sum | cut -d' ' -f1) ~* &* +@all
ACL
mv "$out.tmp" "$out"
