//! [`Store`] on Redis. Key layout (every key starts with the prefix, default
//! `twintune:`):
//!
//! | key | type | content |
//! |---|---|---|
//! | `campaigns` | ZSET | campaign ids scored by creation time (ms) |
//! | `campaign:{id}` | STRING | [`CampaignRecord`] JSON |
//! | `campaign:{id}:optimizers` | HASH | optimiser index -> optimiser state JSON |
//! | `campaign:{id}:counts` | HASH | `applied`, `failed` |
//! | `campaign:{id}:history` | STREAM | id `0-{n+1}` for evaluation n; fields `evaluation optimizer cost best_cost params failed` |
//! | `artifacts:{kind}` | ZSET | artifact ids of kind `model`/`dataset` |
//! | `artifact:{kind}:{id}` | HASH | `info` ([`ArtifactInfo`] JSON), `data` (bytes) |
//! | `worker:{id}` | STRING | [`WorkerInfo`] JSON, expiring (PX) |
//! | `campaign:{id}:trials` | HASH | trial index -> [`TrialRecord`] JSON (with its trace) |
//! | `rigs` | HASH | rig id -> [`RigInfo`] JSON, last registration |
//! | `crystal-models` | HASH | crystal label -> [`CrystalModel`] JSON |

use crate::*;
use redis::AsyncCommands;
use redis::aio::ConnectionManager;

pub const DEFAULT_PREFIX: &str = "twintune:";

/// Creates a campaign only if its record key is absent, all in one script so
/// a crash never leaves a campaign without its optimisers.
const CREATE_SCRIPT: &str = r#"
if redis.call('EXISTS', KEYS[1]) == 1 then return 0 end
redis.call('SET', KEYS[1], ARGV[1])
redis.call('ZADD', KEYS[2], ARGV[2], ARGV[3])
redis.call('HSET', KEYS[4], 'applied', 0, 'failed', 0)
for i = 4, #ARGV do
  redis.call('HSET', KEYS[3], tostring(i - 4), ARGV[i])
end
return 1
"#;

/// A [`Store`] on one Redis server. Cloning is cheap: the ConnectionManager is
/// a multiplexed connection that reconnects on its own after a failure.
#[derive(Clone)]
pub struct RedisStore {
    conn: ConnectionManager,
    prefix: String,
    create: redis::Script,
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
            create: redis::Script::new(CREATE_SCRIPT),
        })
    }

    fn key(&self, rest: &str) -> String {
        format!("{}{rest}", self.prefix)
    }

    /// Queues the writes of one artifact. HSETNX keeps the first copy: ids
    /// are content hashes, so a second write of the same id is the same bytes.
    fn queue_artifact(&self, pipe: &mut redis::Pipeline, info: &ArtifactInfo, data: &[u8]) {
        let kind = info.kind.as_str();
        let key = self.key(&format!("artifact:{kind}:{}", info.id));
        pipe.cmd("HSETNX")
            .arg(&key)
            .arg("info")
            .arg(encode(info))
            .cmd("HSETNX")
            .arg(&key)
            .arg("data")
            .arg(data)
            .zadd(
                self.key(&format!("artifacts:{kind}")),
                &info.id,
                info.created_unix_ms,
            );
    }

    fn campaign_key(&self, id: &str, part: &str) -> String {
        if part.is_empty() {
            self.key(&format!("campaign:{id}"))
        } else {
            self.key(&format!("campaign:{id}:{part}"))
        }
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
    })
}

impl Store for RedisStore {
    async fn create_campaign(
        &self,
        record: &CampaignRecord,
        optimizers: &[String],
    ) -> StoreResult<()> {
        let mut conn = self.conn.clone();
        let mut inv = self.create.prepare_invoke();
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
        let created: i64 = inv.invoke_async(&mut conn).await?;
        if created == 0 {
            return Err(StoreError::CampaignExists(record.id.clone()));
        }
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
        let mut pipe = redis::pipe();
        // MULTI/EXEC: all of it or none of it. Errors are collected rather than
        // aborting so that a replayed commit (its reply lost to a dropped
        // connection) is harmless: the history XADDs with explicit ids then fail
        // with "equal or smaller" and everything else is absolute.
        pipe.atomic().ignore_errors();
        for (info, data) in &commit.artifacts {
            self.queue_artifact(&mut pipe, info, data);
        }
        for m in &commit.crystal_models {
            pipe.hset(self.key("crystal-models"), &m.crystal, encode(m));
        }
        for c in &commit.campaigns {
            if let Some(r) = &c.record {
                pipe.set(self.campaign_key(&c.id, ""), encode(r));
            }
            if !c.optimizers.is_empty() {
                let items: Vec<(String, &str)> = c
                    .optimizers
                    .iter()
                    .map(|(i, s)| (i.to_string(), s.as_str()))
                    .collect();
                pipe.hset_multiple(self.campaign_key(&c.id, "optimizers"), &items);
            }
            pipe.hset_multiple(
                self.campaign_key(&c.id, "counts"),
                &[("applied", c.applied), ("failed", c.failed)],
            );
            let hkey = self.campaign_key(&c.id, "history");
            for e in &c.history {
                pipe.cmd("XADD")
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
                    .arg(if e.failed { "1" } else { "0" });
            }
            if !c.trials.is_empty() {
                let items: Vec<(String, String)> = c
                    .trials
                    .iter()
                    .map(|t| (t.index.to_string(), encode(t)))
                    .collect();
                pipe.hset_multiple(self.campaign_key(&c.id, "trials"), &items);
            }
            if !c.samples.is_empty() {
                let items: Vec<(String, String)> = c
                    .samples
                    .iter()
                    .map(|chunk| (chunk.start.to_string(), encode(&chunk.samples)))
                    .collect();
                pipe.hset_multiple(self.campaign_key(&c.id, "samples"), &items);
            }
            if c.drop_samples {
                pipe.del(self.campaign_key(&c.id, "samples"));
            }
        }
        if pipe.is_empty() {
            return Ok(());
        }
        let mut conn = self.conn.clone();
        let replies: Vec<redis::RedisResult<redis::Value>> = pipe.query_async(&mut conn).await?;
        for r in replies {
            if let Err(e) = r {
                if !e.to_string().contains("equal or smaller") {
                    return Err(e.into());
                }
            }
        }
        Ok(())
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
        let mut conn = self.conn.clone();
        let mut pipe = redis::pipe();
        pipe.atomic();
        self.queue_artifact(&mut pipe, info, data);
        let _: Vec<redis::Value> = pipe.query_async(&mut conn).await?;
        Ok(())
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
}

#[cfg(test)]
mod tests {
    //! Against a real redis-server started on a free port for each test.
    use super::*;
    use crate::contract;
    use std::process::{Child, Command, Stdio};

    struct Server {
        child: Child,
        url: String,
    }

    impl Drop for Server {
        fn drop(&mut self) {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }

    async fn server() -> Server {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let child = Command::new("redis-server")
            .args([
                "--port",
                &port.to_string(),
                "--save",
                "",
                "--appendonly",
                "no",
            ])
            .stdout(Stdio::null())
            .spawn()
            .expect("redis-server on PATH");
        let url = format!("redis://127.0.0.1:{port}/");
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                std::time::Instant::now() < deadline,
                "redis-server did not start on {port}"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        Server { child, url }
    }

    async fn store(s: &Server) -> RedisStore {
        RedisStore::connect(&s.url, "test:").await.unwrap()
    }

    #[tokio::test]
    async fn commit_applies_states_count_and_history_together() {
        let s = server().await;
        contract::commit_applies_states_count_and_history_together(&store(&s).await).await;
    }

    #[tokio::test]
    async fn create_twice_is_refused_and_list_is_ordered() {
        let s = server().await;
        contract::create_twice_is_refused_and_list_is_ordered(&store(&s).await).await;
    }

    #[tokio::test]
    async fn artifacts_round_trip_by_kind() {
        let s = server().await;
        contract::artifacts_round_trip_by_kind(&store(&s).await).await;
    }

    #[tokio::test]
    async fn trials_rigs_and_crystal_models_round_trip() {
        let s = server().await;
        contract::trials_rigs_and_crystal_models_round_trip(&store(&s).await).await;
    }

    #[tokio::test]
    async fn samples_load_in_order_and_replays_add_nothing() {
        let s = server().await;
        contract::samples_load_in_order_and_replays_add_nothing(&store(&s).await).await;
    }

    #[tokio::test]
    async fn workers_expire_after_ttl() {
        let s = server().await;
        contract::workers_expire_after_ttl(&store(&s).await).await;
    }

    #[tokio::test]
    async fn replayed_commit_adds_no_duplicate_history() {
        let s = server().await;
        let st = store(&s).await;
        st.create_campaign(&contract::record("c", 1), &["{}".into()])
            .await
            .unwrap();
        let commit = Commit {
            campaigns: vec![CampaignCommit {
                id: "c".into(),
                record: None,
                optimizers: vec![(0, "{\"x\":1}".into())],
                applied: 1,
                failed: 0,
                history: vec![contract::entry(0, 3.5)],
                trials: vec![],
                samples: vec![],
                drop_samples: false,
            }],
            ..Default::default()
        };
        st.commit(&commit).await.unwrap();
        st.commit(&commit).await.unwrap();
        assert_eq!(st.history_len("c").await.unwrap(), 1);
        assert_eq!(st.campaign_snapshot("c").await.unwrap().unwrap().applied, 1);
    }

    #[tokio::test]
    async fn every_key_carries_the_prefix() {
        let s = server().await;
        let st = store(&s).await;
        contract::commit_applies_states_count_and_history_together(&st).await;
        let mut conn = st.conn.clone();
        let keys: Vec<String> = conn.keys("*").await.unwrap();
        assert!(!keys.is_empty());
        assert!(keys.iter().all(|k| k.starts_with("test:")), "{keys:?}");
    }

    #[tokio::test]
    async fn connects_with_acl_user_and_password() {
        let s = server().await;
        let st = store(&s).await;
        let mut conn = st.conn.clone();
        let _: () = redis::cmd("ACL")
            .arg(&["SETUSER", "tt", "on", ">secret", "~*", "+@all"])
            .query_async(&mut conn)
            .await
            .unwrap();
        let url = s.url.replace("redis://", "redis://tt:secret@");
        let authed = RedisStore::connect(&url, "acl:").await.unwrap();
        authed
            .create_campaign(&contract::record("x", 1), &[])
            .await
            .unwrap();
        assert!(authed.campaign("x").await.unwrap().is_some());
        let bad = s.url.replace("redis://", "redis://tt:wrong@");
        assert!(RedisStore::connect(&bad, "acl:").await.is_err());
    }

    async fn acl_user(s: &Server, rules: &[&str]) -> String {
        let mut conn = store(s).await.conn.clone();
        let mut args = vec!["SETUSER", "tt", "reset", "on", ">secret"];
        args.extend_from_slice(rules);
        let _: () = redis::cmd("ACL")
            .arg(&args)
            .query_async(&mut conn)
            .await
            .unwrap();
        s.url.replace("redis://", "redis://tt:secret@")
    }

    /// The rules of the deployment's ACL user, read from
    /// deploy/k8s/redis/render-acl.sh, with its key prefix swapped for `prefix`.
    fn deployed_acl_rules(prefix: &str) -> Vec<String> {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../deploy/k8s/redis/render-acl.sh"
        );
        let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{path}: {e}"));
        let line = text
            .lines()
            .find(|l| l.starts_with("user twintune on "))
            .unwrap_or_else(|| panic!("{path}: no `user twintune on` line"));
        // After the password hash: `... | cut -d' ' -f1) RULES`.
        let rules = line
            .split_once("-f1) ")
            .unwrap_or_else(|| panic!("{path}: the twintune user line changed shape"))
            .1;
        rules
            .split_whitespace()
            .map(|t| t.replace("~twintune:*", &format!("~{prefix}*")))
            .collect()
    }

    /// The deployment's ACL user (deploy/k8s/redis): keys under the project
    /// prefix and the commands the store uses, nothing else. The whole store
    /// contract must hold for it.
    #[tokio::test]
    async fn the_whole_contract_holds_for_the_deployed_acl_user() {
        let s = server().await;
        // Each contract check needs a fresh store: one prefix each, all
        // under the user's one key pattern.
        let rules = deployed_acl_rules("lim");
        assert!(rules.iter().any(|r| r == "~lim*"), "{rules:?}");
        let url = acl_user(&s, &[]).await;
        let mut conn = store(&s).await.conn.clone();
        for rule in &rules {
            let r: redis::RedisResult<()> = redis::cmd("ACL")
                .arg(&["SETUSER", "tt", rule.as_str()])
                .query_async(&mut conn)
                .await;
            match r {
                Ok(()) => {}
                // The deployment's Redis (7.4) knows commands an older test
                // server may not (CLIENT SETINFO is 7.2); the client does not
                // need them where they do not exist.
                Err(e) if e.to_string().contains("Unknown command") => {
                    eprintln!("this redis-server does not know {rule}: skipped");
                }
                Err(e) => panic!("ACL rule {rule}: {e}"),
            }
        }
        let mut stores = Vec::new();
        for n in 1..=6 {
            stores.push(
                RedisStore::connect(&url, &format!("lim{n}:"))
                    .await
                    .unwrap(),
            );
        }
        contract::commit_applies_states_count_and_history_together(&stores[0]).await;
        contract::create_twice_is_refused_and_list_is_ordered(&stores[1]).await;
        contract::artifacts_round_trip_by_kind(&stores[2]).await;
        contract::trials_rigs_and_crystal_models_round_trip(&stores[3]).await;
        contract::samples_load_in_order_and_replays_add_nothing(&stores[5]).await;
        let st = &stores[4];
        // Outside the prefix it can do nothing.
        let mut conn = st.conn.clone();
        let r: redis::RedisResult<()> = conn.set("other:key", "x").await;
        assert!(r.is_err_and(|e| e.to_string().to_lowercase().contains("noperm")));
    }

    /// A permission error inside the MULTI must fail the commit, never be
    /// collected and dropped (the coordinator retries a failed commit; a
    /// dropped one would lose applied results silently).
    #[tokio::test]
    async fn a_commit_the_acl_refuses_is_an_error_not_a_silent_loss() {
        let s = server().await;
        // May create campaigns but not write hashes.
        let url = acl_user(
            &s,
            &["~ro:*", "+@all", "-hset", "-hmset", "-evalsha", "-eval"],
        )
        .await;
        let st = RedisStore::connect(&url, "ro:").await.unwrap();
        let mut commit = Commit::default();
        commit.campaigns.push(crate::CampaignCommit {
            id: "c".into(),
            applied: 3,
            ..Default::default()
        });
        let e = st.commit(&commit).await.unwrap_err().to_string();
        assert!(e.to_lowercase().contains("noperm"), "{e}");
    }
}
