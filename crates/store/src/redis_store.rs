//! [`Store`] on Redis. Key layout (every key starts with the prefix, default
//! `twintune:`):
//!
//! | key | type | content |
//! |---|---|---|
//! | `campaigns` | ZSET | campaign ids scored by creation time (ms) |
//! | `campaign:{id}` | STRING | [`CampaignRecord`] JSON |
//! | `campaign:{id}:optimizers` | HASH | optimiser index -> optimiser state JSON |
//! | `campaign:{id}:counts` | HASH | `applied`, `failed` |
//! | `campaign:{id}:history` | STREAM | id `0-{n+1}` for evaluation n; fields `evaluation optimizer cost best_cost params failed violation event_ratio plateau_end_error_um pruned` |
//! | `artifacts:{kind}` | ZSET | artifact ids of kind `model`/`dataset` |
//! | `artifact:{kind}:{id}` | HASH | `info` ([`ArtifactInfo`] JSON), `data` (bytes) |
//! | `worker:{id}` | STRING | [`WorkerInfo`] JSON, expiring (PX) |
//! | `campaign:{id}:trials` | HASH | trial index -> [`TrialRecord`] JSON (with its trace) |
//! | `rigs` | HASH | rig id -> [`RigInfo`] JSON, last registration |
//! | `crystal-models` | HASH | crystal label -> [`CrystalModel`] JSON |
//! | `leader` | STRING | `{owner} {epoch}` of the coordinator holding the lease (PX) |
//! | `epoch` | STRING | counter: one more each time a coordinator takes the lease |
//! | `generation` | STRING | id written by the first coordinator on this store |
//! | `writes` | STRING | counter: one more per fenced write (commit, campaign creation) |
//!
//! Fencing: once a handle holds the lease ([`Store::acquire_leadership`]),
//! every commit and campaign creation runs as one script that first checks
//! the generation (gone: the store restarted empty), the write counter (below
//! what this coordinator saw: an older snapshot) and the epoch (moved on:
//! another coordinator took over), and refuses the write otherwise.

use crate::*;
use redis::AsyncCommands;
use redis::aio::ConnectionManager;

pub const DEFAULT_PREFIX: &str = "twintune:";

/// Creates a campaign only if its record key is absent, all in one script so
/// a crash never leaves a campaign without its optimisers. After the fence:
/// KEYS[4..7] record, index, optimizers, counts; ARGV[4..] record, created
/// ms, id, then the optimiser states. -1 for a record that exists.
const CREATE_BODY: &str = r#"
local err = fence()
if err then return err end
if redis.call('EXISTS', KEYS[4]) == 1 then return -1 end
redis.call('SET', KEYS[4], ARGV[4])
redis.call('ZADD', KEYS[5], ARGV[5], ARGV[6])
redis.call('HSET', KEYS[7], 'applied', 0, 'failed', 0)
for i = 7, #ARGV do
  redis.call('HSET', KEYS[6], tostring(i - 7), ARGV[i])
end
if ARGV[1] == '' then return 0 end
return redis.call('INCR', KEYS[3])
"#;

/// The checks every fenced write runs first. KEYS[1..3]: epoch, generation,
/// writes; ARGV[1..3]: this coordinator's epoch ('' when it holds no lease:
/// unfenced), generation, and the write count it last saw.
const FENCE: &str = r#"
local function fence()
  if ARGV[1] == '' then return nil end
  local g = redis.call('GET', KEYS[2])
  if g ~= ARGV[2] then
    return redis.error_reply('STORELOST the store generation is ' .. (g or 'missing') .. ', this coordinator wrote to ' .. ARGV[2] .. ' (redis restarted empty?)')
  end
  local w = tonumber(redis.call('GET', KEYS[3]) or '0')
  if w < tonumber(ARGV[3]) then
    return redis.error_reply('STORELOST the store holds ' .. w .. ' writes, this coordinator has seen ' .. ARGV[3] .. ' (restored from an older snapshot?)')
  end
  local e = redis.call('GET', KEYS[1])
  if e ~= ARGV[1] then
    return redis.error_reply('FENCED the lease is at epoch ' .. (e or 'missing') .. ', this coordinator holds epoch ' .. ARGV[1])
  end
  return nil
end
"#;

/// A commit: the fence, then commands from ARGV[4..] as `n arg1 .. argn`
/// groups. A replayed XADD ("equal or smaller") is harmless and skipped;
/// any other error stops the script and is returned.
const COMMIT_BODY: &str = r#"
local err = fence()
if err then return err end
local i = 4
while i <= #ARGV do
  local n = tonumber(ARGV[i])
  local r = redis.pcall(unpack(ARGV, i + 1, i + n))
  if type(r) == 'table' and r.err and not string.find(r.err, 'equal or smaller', 1, true) then
    return r
  end
  i = i + n + 1
end
if ARGV[1] == '' then return 0 end
return redis.call('INCR', KEYS[3])
"#;

/// Takes the lease if free. KEYS: leader, epoch, generation, writes; ARGV:
/// owner, ttl ms, a new generation id for a store that has none.
const ACQUIRE_SCRIPT: &str = r#"
if redis.call('EXISTS', KEYS[1]) == 1 then return false end
local e = redis.call('INCR', KEYS[2])
redis.call('SET', KEYS[1], ARGV[1] .. ' ' .. e, 'PX', ARGV[2])
local g = redis.call('GET', KEYS[3])
if not g then
  g = ARGV[3]
  redis.call('SET', KEYS[3], g)
end
local w = tonumber(redis.call('GET', KEYS[4]) or '0')
return {e, g, w}
"#;

/// Extends the lease. KEYS: leader, epoch, generation; ARGV: owner, epoch,
/// ttl ms, generation. 1: held; 0: another coordinator holds it; -1: the
/// store lost its generation. A lease that lapsed with nobody taking it is
/// taken again (a pause shorter than a standby's reaction).
const RENEW_SCRIPT: &str = r#"
if redis.call('GET', KEYS[3]) ~= ARGV[4] then return -1 end
local want = ARGV[1] .. ' ' .. ARGV[2]
local cur = redis.call('GET', KEYS[1])
if cur == want then
  redis.call('PEXPIRE', KEYS[1], ARGV[3])
  return 1
end
if not cur and redis.call('GET', KEYS[2]) == ARGV[2] then
  redis.call('SET', KEYS[1], want, 'PX', ARGV[3])
  return 1
end
return 0
"#;

/// Who this handle writes as, once it holds the lease.
#[derive(Debug)]
struct Fence {
    owner: String,
    epoch: u64,
    generation: String,
    /// The highest write count the store has reported to us.
    writes: u64,
}

/// A [`Store`] on one Redis server. Cloning is cheap: the ConnectionManager is
/// a multiplexed connection that reconnects on its own after a failure.
#[derive(Clone)]
pub struct RedisStore {
    conn: ConnectionManager,
    prefix: String,
    create: redis::Script,
    commit: redis::Script,
    acquire: redis::Script,
    renew: redis::Script,
    /// Shared by clones: the whole coordinator writes as one lease holder.
    fence: std::sync::Arc<std::sync::Mutex<Option<Fence>>>,
}

impl RedisStore {
    /// Connects to `url` (`redis://[user:password@]host:port[/db]`, `rediss://`
    /// for TLS); every key gets `prefix`.
    pub async fn connect(url: &str, prefix: &str) -> StoreResult<Self> {
        let client = redis::Client::open(url)?;
        let conn = client.get_connection_manager().await?;
        Ok(RedisStore {
            conn,
            prefix: prefix.to_string(),
            create: redis::Script::new(&format!("{FENCE}{CREATE_BODY}")),
            commit: redis::Script::new(&format!("{FENCE}{COMMIT_BODY}")),
            acquire: redis::Script::new(ACQUIRE_SCRIPT),
            renew: redis::Script::new(RENEW_SCRIPT),
            fence: Default::default(),
        })
    }

    fn fence(&self) -> std::sync::MutexGuard<'_, Option<Fence>> {
        self.fence.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A fenced script call: the fence's keys and arguments first.
    fn fenced<'a>(&self, script: &'a redis::Script) -> redis::ScriptInvocation<'a> {
        let mut inv = script.prepare_invoke();
        inv.key(self.key("epoch"))
            .key(self.key("generation"))
            .key(self.key("writes"));
        match &*self.fence() {
            Some(f) => inv.arg(f.epoch).arg(&f.generation).arg(f.writes),
            None => inv.arg("").arg("").arg(0),
        };
        inv
    }

    /// Notes the write count a fenced write returned.
    fn saw_writes(&self, writes: u64) {
        if let Some(f) = self.fence().as_mut() {
            f.writes = f.writes.max(writes);
        }
    }

    fn key(&self, rest: &str) -> String {
        format!("{}{rest}", self.prefix)
    }

    /// Queues the writes of one artifact. HSETNX keeps the first copy: ids
    /// are content hashes, so a second write of the same id is the same bytes.
    fn queue_artifact(&self, cmds: &mut Cmds, info: &ArtifactInfo, data: &[u8]) {
        let kind = info.kind.as_str();
        let key = self.key(&format!("artifact:{kind}:{}", info.id));
        cmds.push(Cmd::new("HSETNX").arg(&key).arg("info").arg(encode(info)));
        cmds.push(Cmd::new("HSETNX").arg(&key).arg("data").arg(data));
        cmds.push(
            Cmd::new("ZADD")
                .arg(self.key(&format!("artifacts:{kind}")))
                .arg(info.created_unix_ms)
                .arg(&info.id),
        );
    }

    /// Runs `cmds` as one fenced script: all of them after the fence's
    /// checks, or none.
    async fn run_fenced(&self, cmds: Cmds) -> StoreResult<()> {
        if cmds.is_empty() {
            return Ok(());
        }
        let mut inv = self.fenced(&self.commit);
        for a in &cmds.0 {
            inv.arg(a.as_slice());
        }
        let mut conn = self.conn.clone();
        let writes: u64 = inv.invoke_async(&mut conn).await.map_err(fence_error)?;
        self.saw_writes(writes);
        Ok(())
    }

    fn campaign_key(&self, id: &str, part: &str) -> String {
        if part.is_empty() {
            self.key(&format!("campaign:{id}"))
        } else {
            self.key(&format!("campaign:{id}:{part}"))
        }
    }
}

/// One Redis command for the commit script.
struct Cmd(Vec<Vec<u8>>);

impl Cmd {
    fn new(name: &str) -> Cmd {
        Cmd(vec![name.as_bytes().to_vec()])
    }

    fn arg(mut self, a: impl redis::ToRedisArgs) -> Cmd {
        a.write_redis_args(&mut self.0);
        self
    }
}

/// Commands as the commit script reads them: each its argument count, then
/// its arguments.
#[derive(Default)]
struct Cmds(Vec<Vec<u8>>);

impl Cmds {
    fn push(&mut self, c: Cmd) {
        self.0.push(c.0.len().to_string().into_bytes());
        self.0.extend(c.0);
    }

    fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// HSET of `items` into `key`, in commands small enough for Lua's
    /// `unpack` (a few thousand values at most).
    fn hset<V: redis::ToRedisArgs>(&mut self, key: &str, items: &[(String, V)]) {
        for chunk in items.chunks(500) {
            let mut c = Cmd::new("HSET").arg(key);
            for (f, v) in chunk {
                c = c.arg(f).arg(v);
            }
            self.push(c);
        }
    }
}

/// The fence's refusals as their own errors; anything else as it came.
fn fence_error(e: redis::RedisError) -> StoreError {
    let detail = || e.detail().unwrap_or("").to_string();
    match e.code() {
        Some("FENCED") => StoreError::Fenced(detail()),
        Some("STORELOST") => StoreError::Lost(detail()),
        _ => StoreError::Redis(e),
    }
}

fn stream_id(evaluation: u64) -> String {
    format!("0-{}", evaluation + 1)
}

fn parse_entry(
    fields: &std::collections::HashMap<String, redis::Value>,
) -> StoreResult<HistoryEntry> {
    let get = |name: &str| -> StoreResult<String> {
        match fields.get(name) {
            Some(v) => redis::from_redis_value_ref::<String>(v)
                .map_err(|e| StoreError::Corrupt(format!("history field {name}: {e}"))),
            None => Err(StoreError::Corrupt(format!(
                "history entry lacks field {name}"
            ))),
        }
    };
    let num = |name: &str| -> StoreResult<f64> {
        let s = get(name)?;
        s.parse::<f64>()
            .map_err(|e| StoreError::Corrupt(format!("history field {name} = {s:?}: {e}")))
    };
    Ok(HistoryEntry {
        evaluation: get("evaluation")?
            .parse()
            .map_err(|e| StoreError::Corrupt(format!("history field evaluation: {e}")))?,
        optimizer: get("optimizer")?,
        cost: num("cost")?,
        best_cost: num("best_cost")?,
        params: decode("history params", &get("params")?)?,
        failed: get("failed")? == "1",
        // absent in entries written before constraints: feasible
        violation: if fields.contains_key("violation") {
            num("violation")?
        } else {
            0.0
        },
        event_ratio: if fields.contains_key("event_ratio") {
            num("event_ratio")?
        } else {
            f64::NAN
        },
        plateau_end_error_um: if fields.contains_key("plateau_end_error_um") {
            num("plateau_end_error_um")?
        } else {
            f64::NAN
        },
        // absent in entries written before pruning: a whole run
        pruned: fields.contains_key("pruned") && get("pruned")? == "1",
    })
}

impl Store for RedisStore {
    async fn create_campaign(
        &self,
        record: &CampaignRecord,
        optimizers: &[String],
    ) -> StoreResult<()> {
        let mut conn = self.conn.clone();
        let mut inv = self.fenced(&self.create);
        inv.key(self.campaign_key(&record.id, ""))
            .key(self.key("campaigns"))
            .key(self.campaign_key(&record.id, "optimizers"))
            .key(self.campaign_key(&record.id, "counts"))
            .arg(encode(record))
            .arg(record.created_unix_ms)
            .arg(&record.id);
        for o in optimizers {
            inv.arg(o);
        }
        let writes: i64 = inv.invoke_async(&mut conn).await.map_err(fence_error)?;
        if writes < 0 {
            return Err(StoreError::CampaignExists(record.id.clone()));
        }
        self.saw_writes(writes as u64);
        Ok(())
    }

    async fn campaign(&self, id: &str) -> StoreResult<Option<CampaignRecord>> {
        let mut conn = self.conn.clone();
        let text: Option<String> = conn.get(self.campaign_key(id, "")).await?;
        text.map(|t| decode(&format!("campaign {id}"), &t))
            .transpose()
    }

    async fn campaigns(&self) -> StoreResult<Vec<CampaignRecord>> {
        let mut conn = self.conn.clone();
        let ids: Vec<String> = conn.zrange(self.key("campaigns"), 0, -1).await?;
        if ids.is_empty() {
            return Ok(Vec::new());
        }
        let keys: Vec<String> = ids.iter().map(|id| self.campaign_key(id, "")).collect();
        let texts: Vec<Option<String>> =
            redis::cmd("MGET").arg(&keys).query_async(&mut conn).await?;
        ids.iter()
            .zip(texts)
            .filter_map(|(id, t)| t.map(|t| decode(&format!("campaign {id}"), &t)))
            .collect()
    }

    async fn campaign_snapshot(&self, id: &str) -> StoreResult<Option<CampaignSnapshot>> {
        let mut conn = self.conn.clone();
        // One MULTI so the record, states and counts come from the same moment.
        let (record, states, counts): (Option<String>, Vec<(usize, String)>, Vec<(String, u64)>) =
            redis::pipe()
                .atomic()
                .get(self.campaign_key(id, ""))
                .hgetall(self.campaign_key(id, "optimizers"))
                .hgetall(self.campaign_key(id, "counts"))
                .query_async(&mut conn)
                .await?;
        let Some(record) = record else {
            return Ok(None);
        };
        let record: CampaignRecord = decode(&format!("campaign {id}"), &record)?;
        let mut states = states;
        states.sort_by_key(|(i, _)| *i);
        if states.iter().enumerate().any(|(pos, (i, _))| pos != *i) {
            return Err(StoreError::Corrupt(format!(
                "campaign {id} optimizer indices are not contiguous"
            )));
        }
        let count = |name: &str| {
            counts
                .iter()
                .find(|(k, _)| k == name)
                .map(|(_, v)| *v)
                .unwrap_or(0)
        };
        Ok(Some(CampaignSnapshot {
            record,
            optimizers: states.into_iter().map(|(_, s)| s).collect(),
            applied: count("applied"),
            failed: count("failed"),
        }))
    }

    async fn commit(&self, commit: &Commit) -> StoreResult<()> {
        // One script: all of it or none of it (the fence first). A replayed
        // commit (its reply lost to a dropped connection) is harmless: the
        // history XADDs with explicit ids then fail with "equal or smaller",
        // which the script skips, and everything else is absolute.
        let mut cmds = Cmds::default();
        for (info, data) in &commit.artifacts {
            self.queue_artifact(&mut cmds, info, data);
        }
        for m in &commit.crystal_models {
            cmds.push(
                Cmd::new("HSET")
                    .arg(self.key("crystal-models"))
                    .arg(&m.crystal)
                    .arg(encode(m)),
            );
        }
        for c in &commit.campaigns {
            if let Some(r) = &c.record {
                cmds.push(
                    Cmd::new("SET")
                        .arg(self.campaign_key(&c.id, ""))
                        .arg(encode(r)),
                );
            }
            let states: Vec<(String, &str)> = c
                .optimizers
                .iter()
                .map(|(i, s)| (i.to_string(), s.as_str()))
                .collect();
            cmds.hset(&self.campaign_key(&c.id, "optimizers"), &states);
            cmds.hset(
                &self.campaign_key(&c.id, "counts"),
                &[
                    ("applied".to_string(), c.applied),
                    ("failed".to_string(), c.failed),
                ],
            );
            let hkey = self.campaign_key(&c.id, "history");
            for e in &c.history {
                cmds.push(
                    Cmd::new("XADD")
                        .arg(&hkey)
                        .arg(stream_id(e.evaluation))
                        .arg("evaluation")
                        .arg(e.evaluation)
                        .arg("optimizer")
                        .arg(&e.optimizer)
                        .arg("cost")
                        .arg(e.cost.to_string())
                        .arg("best_cost")
                        .arg(e.best_cost.to_string())
                        .arg("params")
                        .arg(encode(&e.params))
                        .arg("failed")
                        .arg(if e.failed { "1" } else { "0" })
                        .arg("violation")
                        .arg(e.violation.to_string())
                        .arg("event_ratio")
                        .arg(e.event_ratio.to_string())
                        .arg("plateau_end_error_um")
                        .arg(e.plateau_end_error_um.to_string())
                        .arg("pruned")
                        .arg(if e.pruned { "1" } else { "0" }),
                );
            }
            let trials: Vec<(String, String)> = c
                .trials
                .iter()
                .map(|t| (t.index.to_string(), encode(t)))
                .collect();
            cmds.hset(&self.campaign_key(&c.id, "trials"), &trials);
            let samples: Vec<(String, String)> = c
                .samples
                .iter()
                .map(|chunk| (chunk.start.to_string(), encode(&chunk.samples)))
                .collect();
            cmds.hset(&self.campaign_key(&c.id, "samples"), &samples);
            if c.drop_samples {
                cmds.push(Cmd::new("DEL").arg(self.campaign_key(&c.id, "samples")));
            }
        }
        self.run_fenced(cmds).await
    }

    async fn history(&self, id: &str, start: u64, count: usize) -> StoreResult<Vec<HistoryEntry>> {
        let mut conn = self.conn.clone();
        let reply: redis::streams::StreamRangeReply = conn
            .xrange_count(
                self.campaign_key(id, "history"),
                stream_id(start),
                "+",
                count,
            )
            .await?;
        reply.ids.iter().map(|e| parse_entry(&e.map)).collect()
    }

    async fn history_len(&self, id: &str) -> StoreResult<u64> {
        let mut conn = self.conn.clone();
        Ok(conn.xlen(self.campaign_key(id, "history")).await?)
    }

    async fn put_artifact(&self, info: &ArtifactInfo, data: &[u8]) -> StoreResult<()> {
        let mut cmds = Cmds::default();
        self.queue_artifact(&mut cmds, info, data);
        self.run_fenced(cmds).await
    }

    async fn artifact(
        &self,
        kind: ArtifactKind,
        id: &str,
    ) -> StoreResult<Option<(ArtifactInfo, Vec<u8>)>> {
        let mut conn = self.conn.clone();
        let key = self.key(&format!("artifact:{}:{id}", kind.as_str()));
        let (info, data): (Option<String>, Option<Vec<u8>>) = redis::pipe()
            .hget(&key, "info")
            .hget(&key, "data")
            .query_async(&mut conn)
            .await?;
        match (info, data) {
            (Some(info), Some(data)) => Ok(Some((decode(&format!("artifact {id}"), &info)?, data))),
            _ => Ok(None),
        }
    }

    async fn artifacts(&self, kind: ArtifactKind) -> StoreResult<Vec<ArtifactInfo>> {
        let mut conn = self.conn.clone();
        let mut ids: Vec<String> = conn
            .zrange(self.key(&format!("artifacts:{}", kind.as_str())), 0, -1)
            .await?;
        ids.sort();
        let mut out = Vec::with_capacity(ids.len());
        for id in ids {
            let info: Option<String> = conn
                .hget(
                    self.key(&format!("artifact:{}:{id}", kind.as_str())),
                    "info",
                )
                .await?;
            if let Some(info) = info {
                out.push(decode(&format!("artifact {id}"), &info)?);
            }
        }
        Ok(out)
    }

    async fn register_worker(&self, info: &WorkerInfo, ttl: Duration) -> StoreResult<()> {
        let mut conn = self.conn.clone();
        let _: () = redis::cmd("SET")
            .arg(self.key(&format!("worker:{}", info.id)))
            .arg(encode(info))
            .arg("PX")
            .arg(ttl.as_millis().max(1) as u64)
            .query_async(&mut conn)
            .await?;
        Ok(())
    }

    async fn workers(&self) -> StoreResult<Vec<WorkerInfo>> {
        let mut conn = self.conn.clone();
        let pattern = self.key("worker:*");
        let mut keys: Vec<String> = Vec::new();
        let mut cursor: u64 = 0;
        loop {
            let (next, batch): (u64, Vec<String>) = redis::cmd("SCAN")
                .arg(cursor)
                .arg("MATCH")
                .arg(&pattern)
                .arg("COUNT")
                .arg(500)
                .query_async(&mut conn)
                .await?;
            keys.extend(batch);
            if next == 0 {
                break;
            }
            cursor = next;
        }
        if keys.is_empty() {
            return Ok(Vec::new());
        }
        let texts: Vec<Option<String>> =
            redis::cmd("MGET").arg(&keys).query_async(&mut conn).await?;
        let mut out: Vec<WorkerInfo> = texts
            .into_iter()
            .flatten()
            .map(|t| decode("worker", &t))
            .collect::<StoreResult<_>>()?;
        out.sort_by(|a, b| a.id.cmp(&b.id));
        Ok(out)
    }

    async fn trials(&self, campaign: &str) -> StoreResult<Vec<TrialRecord>> {
        let mut conn = self.conn.clone();
        let all: std::collections::HashMap<String, String> =
            conn.hgetall(self.campaign_key(campaign, "trials")).await?;
        let mut out: Vec<TrialRecord> = all
            .values()
            .map(|t| decode(&format!("trial of campaign {campaign}"), t))
            .collect::<StoreResult<_>>()?;
        out.sort_by_key(|t| t.index);
        Ok(out)
    }

    async fn samples(&self, campaign: &str) -> StoreResult<Vec<CollectedSample>> {
        let mut conn = self.conn.clone();
        let all: std::collections::HashMap<String, String> =
            conn.hgetall(self.campaign_key(campaign, "samples")).await?;
        let what = format!("samples of campaign {campaign}");
        let chunks = all
            .iter()
            .map(|(start, text)| {
                let start = start
                    .parse::<u64>()
                    .map_err(|_| StoreError::Corrupt(format!("{what}: chunk key {start:?}")))?;
                Ok(SampleChunk {
                    start,
                    samples: decode(&what, text)?,
                })
            })
            .collect::<StoreResult<Vec<_>>>()?;
        Ok(crate::contiguous(chunks))
    }

    async fn put_rig(&self, info: &RigInfo) -> StoreResult<()> {
        let mut conn = self.conn.clone();
        let _: () = conn.hset(self.key("rigs"), &info.id, encode(info)).await?;
        Ok(())
    }

    async fn rigs(&self) -> StoreResult<Vec<RigInfo>> {
        let mut conn = self.conn.clone();
        let all: std::collections::HashMap<String, String> = conn.hgetall(self.key("rigs")).await?;
        let mut out: Vec<RigInfo> = all
            .iter()
            .map(|(id, t)| decode(&format!("rig {id}"), t))
            .collect::<StoreResult<_>>()?;
        out.sort_by(|a, b| a.id.cmp(&b.id));
        Ok(out)
    }

    async fn put_crystal_model(&self, model: &CrystalModel) -> StoreResult<()> {
        let mut conn = self.conn.clone();
        let _: () = conn
            .hset(self.key("crystal-models"), &model.crystal, encode(model))
            .await?;
        Ok(())
    }

    async fn crystal_models(&self) -> StoreResult<Vec<CrystalModel>> {
        let mut conn = self.conn.clone();
        let all: std::collections::HashMap<String, String> =
            conn.hgetall(self.key("crystal-models")).await?;
        let mut out: Vec<CrystalModel> = all
            .iter()
            .map(|(c, t)| decode(&format!("model of crystal {c}"), t))
            .collect::<StoreResult<_>>()?;
        out.sort_by(|a, b| a.crystal.cmp(&b.crystal));
        Ok(out)
    }

    async fn acquire_leadership(
        &self,
        owner: &str,
        ttl: Duration,
    ) -> StoreResult<Option<Leadership>> {
        let mut conn = self.conn.clone();
        let fresh = uuid::Uuid::new_v4().simple().to_string();
        let got: Option<(u64, String, u64)> = self
            .acquire
            .key(self.key("leader"))
            .key(self.key("epoch"))
            .key(self.key("generation"))
            .key(self.key("writes"))
            .arg(owner)
            .arg(ttl.as_millis().max(1) as u64)
            .arg(fresh)
            .invoke_async(&mut conn)
            .await?;
        let Some((epoch, generation, writes)) = got else {
            return Ok(None);
        };
        *self.fence() = Some(Fence {
            owner: owner.to_string(),
            epoch,
            generation: generation.clone(),
            writes,
        });
        Ok(Some(Leadership {
            epoch,
            generation,
            writes,
        }))
    }

    async fn renew_leadership(&self, ttl: Duration) -> StoreResult<bool> {
        let (owner, epoch, generation) = match &*self.fence() {
            Some(f) => (f.owner.clone(), f.epoch, f.generation.clone()),
            None => return Ok(false),
        };
        let mut conn = self.conn.clone();
        let held: i64 = self
            .renew
            .key(self.key("leader"))
            .key(self.key("epoch"))
            .key(self.key("generation"))
            .arg(owner)
            .arg(epoch)
            .arg(ttl.as_millis().max(1) as u64)
            .arg(&generation)
            .invoke_async(&mut conn)
            .await?;
        match held {
            1 => Ok(true),
            0 => Ok(false),
            _ => Err(StoreError::Lost(format!(
                "the store generation is no longer {generation} (redis restarted empty?)"
            ))),
        }
    }
}

#[cfg(test)]
mod tests;
