"""One frame's transaction on the Redis store: staging the checkpoint's bulk, and the fenced commit
(sent on the session node's own connection, with its ``WAIT`` where replicas must have the frame)."""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING, Any

import redis

from service.api.store.base import KeptChange, LockLostError, PoseRecord, StoreUnavailableError
from service.api.store.redis_keys import DOWN, key

if TYPE_CHECKING:
    from service.api.store.redis_store import RedisStore

__all__ = ["COMMIT_SCRIPT", "RedisFrame", "script_sha", "staged_key"]

_NOT_RUN = (redis.exceptions.NoScriptError, redis.exceptions.AskError)  # the script did not run: send it again
_DOWN = DOWN


def staged_key(session_id: str, token: str) -> str:
    """The key a lock holder stages its checkpoint's bulk under."""
    return key(session_id, f"state:{token}")


# The state blob (~0.6 MB) is SET under a key of the holder's own first (staged while the frame is
# tracked, or just before this script on the same connection), which the script moves into place
# (RENAME: no copy) only while the lock holds the token: a blob passed to a script as an argument is
# copied twice (~1.5 ms more per frame). A staged bulk gets the checkpoint's rest appended (a few
# hundred bytes). The checkpoint's write-once segments (KeptChange: the local map's kept keyframe images)
# live in a hash beside it, each written once, in the same step.
# KEYS: lock, traj, state, meta, staged state, ground truth, reset generation, kept segments;
# ARGV: token, record, ttl (s), rest ('' = none), n kept segments added, then n (name, segment) pairs,
# then the names dropped.
# 1 = committed, 0 = lock lost, -1 = the staged bulk is gone
COMMIT_SCRIPT = """
if redis.call('get', KEYS[1]) ~= ARGV[1] then
  redis.call('del', KEYS[5])
  return 0
end
if ARGV[4] ~= '' then
  if redis.call('exists', KEYS[5]) == 0 then return -1 end
  redis.call('append', KEYS[5], ARGV[4])
end
redis.call('rename', KEYS[5], KEYS[3])
redis.call('xadd', KEYS[2], '*', 'r', ARGV[2])
local added = 5 + 2 * tonumber(ARGV[5])
if added > 5 then redis.call('hset', KEYS[8], unpack(ARGV, 6, added)) end
if #ARGV > added then redis.call('hdel', KEYS[8], unpack(ARGV, added + 1, #ARGV)) end
for _, i in ipairs({2, 3, 4, 6, 7, 8}) do redis.call('expire', KEYS[i], ARGV[3]) end
redis.call('del', KEYS[1])
return 1
"""
COMMIT_SHA = hashlib.sha1(COMMIT_SCRIPT.encode()).hexdigest()


def script_sha(text: str) -> str:
    """The digest a server knows a script by (EVALSHA)."""
    return hashlib.sha1(text.encode()).hexdigest()


class RedisFrame:
    def __init__(self, store: RedisStore, session_id: str, token: str, meta: dict[str, Any],
                 last: PoseRecord | None, expiry_ms: int, watched: bool = False,
                 generation: str = "0") -> None:  # fmt: skip
        self.store, self.session_id, self.token, self.meta, self.last = store, session_id, token, meta, last
        self.watched, self.generation = watched, generation
        self.staged_key = staged_key(session_id, token)
        # the commit script's keys
        self.keys = [key(session_id, what) for what in ("lock", "traj", "state", "meta")]
        self.keys += [self.staged_key, key(session_id, "gt"), key(session_id, "gen"), key(session_id, "kept")]
        self.expiry_ms = expiry_ms
        self.committed = False

    def stage(self, bulk: bytes) -> None:
        # lives no longer than the lock: a holder that dies leaves nothing behind for long
        self.store._call(self.store.r.set, self.staged_key, bulk, px=self.expiry_ms)

    def replicated(self) -> None:
        # a write of its own (the lock rewritten as it is) on the session's node, then WAIT: replication is
        # in order, so replicas that have it have every earlier write of the session, its last commit too
        if self.store.wait_replicas:
            _, acked = self.store.on_node(self.session_id, [("SET", key(self.session_id, "lock"), self.token,
                                                             "XX", "KEEPTTL")])  # fmt: skip
            self.store.check_replicated(acked, "the frame")

    def _evalsha(self, record: PoseRecord, rest: bytes, ttl_s: int, kept: KeptChange | None) -> tuple[Any, ...]:
        """The commit script (EVALSHA directly: a Script object in a pipeline costs a SCRIPT EXISTS round trip
        per call)."""
        kept = kept or KeptChange()
        pairs = [part for name, segment in kept.add.items() for part in (name, segment)]
        return ("EVALSHA", COMMIT_SHA, len(self.keys), *self.keys, self.token, record.to_compact(), ttl_s, rest,
                len(kept.add), *pairs, *kept.drop)  # fmt: skip

    def commit(self, record: PoseRecord, state: bytes, ttl_s: int, staged: bool = False,
               kept: KeptChange | None = None) -> None:  # fmt: skip
        if staged and not state:
            raise ValueError("a staged commit needs the checkpoint's rest")
        commands = [] if staged else [("SET", self.staged_key, state, "PX", self.expiry_ms)]
        commands.append(self._evalsha(record, state if staged else b"", ttl_s, kept))
        replies, acked = self.store.on_node(self.session_id, commands, COMMIT_SCRIPT)
        self._check(replies[-1])
        self.store.check_replicated(acked, "the frame")

    def _check(self, done: int) -> None:
        if done == -1:
            raise LockLostError(f"the staged checkpoint of session {self.session_id} is gone (Redis restarted?)")
        if not done:
            raise LockLostError(f"the lock of session {self.session_id} expired before its frame was committed")
        self.committed = True

    def send_commit(self, record: PoseRecord, rest: bytes, ttl_s: int,
                    kept: KeptChange | None = None) -> _PendingCommit:  # fmt: skip
        if not rest:
            raise ValueError("a staged commit needs the checkpoint's rest")
        store = self.store
        commands = [self._evalsha(record, rest, ttl_s, kept), *store.waits()]
        try:
            pool = store.node(self.session_id).connection_pool
            conn = pool.get_connection()  # connects when the pool has none: may fail
        except _DOWN:
            if not store.cluster:
                raise StoreUnavailableError(f"Redis at {store.url} is unreachable") from None
            # a primary gone: committed at wait() through the cluster's own retries (nothing was sent)
            store.refresh_topology()
            return _PendingCommit(self, None, None, (record, rest, ttl_s, kept), len(commands))
        try:
            store._call(conn.send_packed_command, conn.pack_commands(commands))  # type: ignore[no-untyped-call]
        except BaseException:
            pool.release(conn)
            raise
        return _PendingCommit(self, conn, pool, (record, rest, ttl_s, kept), len(commands))


class _PendingCommit:
    """A commit (and its WAIT) sent on a connection taken from the session node's pool, the replies not
    read yet; ``conn`` None: nothing was sent, the commit runs at :meth:`wait`."""

    def __init__(self, txn: RedisFrame, conn: Any, pool: Any,
                 args: tuple[PoseRecord, bytes, int, KeptChange | None], replies: int) -> None:  # fmt: skip
        self.txn, self.conn, self.pool, self.args, self.replies = txn, conn, pool, args, replies

    def wait(self) -> None:
        store = self.txn.store
        record, rest, ttl_s, kept = self.args
        if self.conn is None:
            self.txn.commit(record, rest, ttl_s, staged=True, kept=kept)
            return
        replies: list[Any] = []
        try:
            for _ in range(self.replies):  # every reply is read, errors too: the connection goes back clean
                try:
                    replies.append(self.conn.read_response())
                except redis.exceptions.ResponseError as exc:
                    replies.append(exc)
        except _DOWN as exc:
            self.conn.disconnect()
            store.refresh_topology()
            raise StoreUnavailableError(f"Redis at {store.url} went away during a commit: {exc}") from exc
        finally:
            self.pool.release(self.conn)
        done = replies[0]
        if isinstance(done, _NOT_RUN):  # a restarted Redis forgot the script, or the slot moved: nothing ran
            if isinstance(done, redis.exceptions.AskError):
                store.refresh_topology()
            self.txn.commit(record, rest, ttl_s, staged=True, kept=kept)  # loads it where needed and commits
            return
        for reply in replies:  # CLUSTERDOWN, TRYAGAIN, READONLY (a primary demoted), OOM, ...: a store problem
            if isinstance(reply, Exception):
                store.refresh_topology()
                raise StoreUnavailableError(f"Redis at {store.url} refused the commit: {reply}") from reply
        self.txn._check(done)
        if self.replies > 1:
            store.check_replicated(int(replies[1]), "the frame")
