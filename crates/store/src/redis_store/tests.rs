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
    for n in 1..=7 {
        stores.push(
            RedisStore::connect(&url, &format!("lim{n}:"))
                .await
                .unwrap(),
        );
    }
    // Fenced, as the coordinator writes: the lease scripts and the
    // write counter are within the rules too.
    for st in &stores[..2] {
        assert!(
            st.acquire_leadership("c", Duration::from_secs(30))
                .await
                .unwrap()
                .is_some()
        );
        assert!(st.renew_leadership(Duration::from_secs(30)).await.unwrap());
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

fn commit_of(id: &str, applied: u64) -> Commit {
    let mut commit = Commit::default();
    commit.campaigns.push(crate::CampaignCommit {
        id: id.into(),
        applied,
        ..Default::default()
    });
    commit
}

async fn applied(st: &RedisStore, id: &str) -> Option<String> {
    let mut conn = st.conn.clone();
    conn.hget(st.campaign_key(id, "counts"), "applied")
        .await
        .unwrap()
}

/// Waits until nobody holds the lease (it expired): the passing of time
/// is the property here, so poll the key rather than sleep a guess.
async fn until_lease_lapses(st: &RedisStore) {
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    loop {
        let mut conn = st.conn.clone();
        let held: bool = conn.exists(st.key("leader")).await.unwrap();
        if !held {
            return;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "the lease never lapsed"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// One lease holder at a time; once another coordinator took the lease,
/// the old one's commits, campaign creations and renewals are refused
/// and nothing of them lands.
#[tokio::test]
async fn a_coordinator_whose_lease_was_taken_can_write_nothing() {
    let s = server().await;
    let old = store(&s).await;
    let new = store(&s).await;
    let short = Duration::from_millis(200);
    let first = old.acquire_leadership("old", short).await.unwrap().unwrap();
    assert!(
        new.acquire_leadership("new", short)
            .await
            .unwrap()
            .is_none(),
        "two holders"
    );
    old.commit(&commit_of("c", 1)).await.unwrap();
    until_lease_lapses(&old).await;
    let second = new
        .acquire_leadership("new", Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(second.epoch, first.epoch + 1);
    assert_eq!(
        second.generation, first.generation,
        "same store, same generation"
    );
    let e = old.commit(&commit_of("c", 99)).await.unwrap_err();
    assert!(
        matches!(e, StoreError::Fenced(_)) && e.is_permanent(),
        "{e}"
    );
    assert!(e.to_string().contains("epoch"), "{e}");
    let rec = contract::record("late", 1);
    assert!(matches!(
        old.create_campaign(&rec, &["{}".into()]).await,
        Err(StoreError::Fenced(_))
    ));
    assert!(
        !old.renew_leadership(short).await.unwrap(),
        "renewed a lease it lost"
    );
    assert_eq!(
        applied(&new, "c").await.as_deref(),
        Some("1"),
        "the late commit landed"
    );
    assert!(new.campaign("late").await.unwrap().is_none());
    new.commit(&commit_of("c", 2)).await.unwrap();
    assert_eq!(applied(&new, "c").await.as_deref(), Some("2"));
}

/// A holder paused past its lease, with nobody taking over, takes it
/// back on renewal; while it holds it, nobody else can.
#[tokio::test]
async fn a_lapsed_lease_nobody_took_is_renewed_by_its_holder() {
    let s = server().await;
    let a = store(&s).await;
    let b = store(&s).await;
    let short = Duration::from_millis(100);
    a.acquire_leadership("a", short).await.unwrap().unwrap();
    until_lease_lapses(&a).await;
    assert!(a.renew_leadership(Duration::from_secs(30)).await.unwrap());
    assert!(b.acquire_leadership("b", short).await.unwrap().is_none());
    a.commit(&commit_of("c", 3)).await.unwrap();
}

/// A store that restarted empty (generation gone) or came back from an
/// older snapshot (fewer writes than this coordinator saw) refuses the
/// fenced writes, saying which.
#[tokio::test]
async fn a_store_that_lost_writes_refuses_fenced_writes_and_says_what_it_found() {
    let s = server().await;
    let st = store(&s).await;
    st.acquire_leadership("a", Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    st.commit(&commit_of("c", 1)).await.unwrap();
    st.commit(&commit_of("c", 2)).await.unwrap();
    let mut conn = st.conn.clone();
    // An older snapshot: the counter as it was after the first commit.
    let () = conn.set(st.key("writes"), 1).await.unwrap();
    let e = st.commit(&commit_of("c", 3)).await.unwrap_err();
    assert!(matches!(e, StoreError::Lost(_)) && e.is_permanent(), "{e}");
    assert!(e.to_string().contains("older snapshot"), "{e}");
    assert_eq!(applied(&st, "c").await.as_deref(), Some("2"));
    let () = redis::cmd("FLUSHALL").query_async(&mut conn).await.unwrap();
    let e = st.commit(&commit_of("c", 3)).await.unwrap_err();
    assert!(e.to_string().contains("restarted empty"), "{e}");
    assert!(matches!(
        st.renew_leadership(Duration::from_secs(30)).await,
        Err(StoreError::Lost(_))
    ));
    assert!(
        applied(&st, "c").await.is_none(),
        "wrote on top of the hole"
    );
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
    let e = st.commit(&commit).await.unwrap_err();
    assert!(
        e.is_permanent(),
        "a refusal for good must not be retried for ever: {e}"
    );
    let e = e.to_string();
    assert!(e.to_lowercase().contains("noperm"), "{e}");
}
