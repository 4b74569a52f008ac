//! The web dashboard across processes, in a real browser: redis-server, a
//! coordinator with `--dashboard`, a worker, a `twintune rig-sim` device
//! with a pulse log and a rig agent, and headless Chromium driven over
//! WebDriver (tests/src/browser.rs). Screenshots of each page go to
//! `target/tmp/dashboard/`. Needs `cargo build -p twintune` and Debian's
//! chromium and chromium-driver (scripts/test.sh installs both).

use std::path::PathBuf;
use std::time::{Duration, Instant};
use twintune_tests::browser::{Browser, http};
use twintune_tests::*;

fn shots() -> PathBuf {
    PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("dashboard")
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as u64
}

/// The CSRF value a page's forms carry.
fn csrf_of(html: &str) -> String {
    let at = html
        .find("name=\"csrf\" value=\"")
        .unwrap_or_else(|| panic!("no csrf field in {html}"));
    let rest = &html[at + "name=\"csrf\" value=\"".len()..];
    rest[..rest.find('"').unwrap()].to_string()
}

/// What must hold: a running campaign shows on the index; its page draws
/// the running trial's trace and the trace grows while the trial runs
/// (pushed by the event stream, not by reloading); the e-stop control
/// stops the rig (no pulse in the device's log after it, the trial stored
/// aborted, the campaign waiting); each page weighs under 300 KB; a POST
/// from another origin changes nothing; unknown ids get a 404 naming them.
#[test]
fn the_dashboard_shows_a_campaign_live_and_its_estop_stops_the_rig() {
    let redis = Redis::start();
    let dash = free_port();
    let coord = Coordinator::start(
        &redis,
        free_port(),
        &[
            "--batch-size",
            "8",
            "--dashboard",
            &format!("127.0.0.1:{dash}"),
        ],
    );
    let url = coord.url();
    let _w = worker(&url, "w1");
    let dir = tempfile::tempdir().unwrap();
    // 10 ms per iteration: a 3000-iteration trial lasts about 30 s.
    let sim = SimRig::start(
        &url,
        dir.path(),
        "examples/crystal.toml",
        "rig-d",
        &["--cooling-ms", "10"],
    );
    let log = sim.log.clone();
    let base = format!("http://127.0.0.1:{dash}");
    let browser = Browser::start();

    // A campaign that appears on the index as it is submitted.
    browser.goto(&format!("{base}/"));
    let id = submit(&url, &rig_campaign(dir.path(), "rig-d", 300, 3000, 1));
    let row = format!("tr[data-campaign=\"{id}\"]");
    wait_until("the campaign on the index", Duration::from_secs(20), || {
        browser.attr(&row, "data-campaign").is_some()
    });
    assert!(
        browser.text(&row).unwrap().contains("running"),
        "{:?}",
        browser.text(&row)
    );
    browser.screenshot(&shots().join("index.png"));

    // Its page: the first rig trial's trace grows as it runs.
    browser.goto(&format!("{base}/campaigns/{id}"));
    // the law its controllers run: a campaign file that names none runs
    // the paper's
    assert_eq!(browser.text("#law").as_deref(), Some("paper"));
    let rows = |b: &Browser| {
        b.attr("p.trace-info.running", "data-rows")
            .and_then(|r| r.parse::<u64>().ok())
    };
    let mut first = 0;
    wait_until(
        "a trial running on the page",
        Duration::from_secs(240),
        || {
            first = rows(&browser).unwrap_or(0);
            first > 0
        },
    );
    // Every swap of the running trial, with its time, as the page sees it.
    browser.execute(
        "window.__swaps = []; new MutationObserver(() => { \
           const e = document.querySelector('p.trace-info.running'); \
           if (e) window.__swaps.push([Date.now(), Number(e.dataset.rows)]); \
         }).observe(document.getElementById('running'), { childList: true, subtree: true }); \
         return null;",
    );
    let loaded_at = browser.execute("return performance.timeOrigin + performance.now();");
    let mut grown = first;
    wait_until(
        "the trace to grow on the page",
        Duration::from_secs(20),
        || {
            grown = rows(&browser).unwrap_or(0);
            grown > first + 200
        },
    );
    // the model is trained by now (a trial runs): the page names its twin,
    // the network where the campaign file names none
    let page = http(dash, "GET", &format!("/campaigns/{id}"), &[], "");
    assert!(page.body.contains("<th>twin</th>"), "{}", page.body);
    assert!(page.body.contains("<td>network</td>"), "{}", page.body);
    // the page was not reloaded: the rows came over the event stream
    assert_eq!(
        browser.execute("return performance.getEntriesByType('navigation').length;"),
        1
    );
    assert!(loaded_at.is_number());
    // How often the page drew new rows while they streamed in (a figure for
    // BENCHMARKS.md, not a check: the agent sends rows every 20 or 1 s).
    let swaps = browser.execute("return window.__swaps;");
    let times: Vec<u64> = swaps
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p[0].as_f64().unwrap() as u64)
        .collect();
    let mut gaps: Vec<u64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_unstable();
    eprintln!(
        "running trial on the page: {} swaps, gap between swaps median {:?} ms, max {:?} ms",
        times.len(),
        gaps.get(gaps.len() / 2),
        gaps.last()
    );
    let svg = browser.execute("return document.querySelectorAll('#running svg').length;");
    assert_eq!(svg, 2, "tracking and voltage figures");
    let weight = browser
        .execute("return document.documentElement.outerHTML.length;")
        .as_u64()
        .unwrap();
    assert!(weight < 300_000, "campaign page is {weight} bytes");
    let assets: usize = ["/static/dashboard.css", "/static/dashboard.js"]
        .iter()
        .map(|p| http(dash, "GET", p, &[], "").body.len())
        .sum();
    eprintln!("campaign page: {weight} bytes of markup, {assets} bytes of script and style");
    browser.screenshot(&shots().join("campaign.png"));

    // Another origin cannot stop the rig or cancel the campaign.
    let rigs_html = http(dash, "GET", "/rigs", &[], "").body;
    let csrf = csrf_of(&rigs_html);
    let form = format!("csrf={csrf}");
    let evil = [
        ("Origin", "http://evil.example"),
        ("Content-Type", "application/x-www-form-urlencoded"),
    ];
    assert_eq!(
        http(dash, "POST", "/rigs/rig-d/estop", &evil, &form).status,
        403
    );
    assert_eq!(
        http(
            dash,
            "POST",
            &format!("/campaigns/{id}/cancel"),
            &evil,
            &form
        )
        .status,
        403
    );
    let plain = [("Content-Type", "application/x-www-form-urlencoded")];
    assert_eq!(
        http(dash, "POST", "/rigs/rig-d/estop", &plain, "csrf=stale").status,
        403,
        "a stale CSRF value is refused"
    );
    let before = pulses(&log).len();
    std::thread::sleep(Duration::from_millis(300));
    assert!(pulses(&log).len() > before, "the rig still fires");
    assert_eq!(status(&url, &id).unwrap()["state"], "running");

    // Unknown ids: a 404 naming them.
    let missing = http(dash, "GET", "/campaigns/no-such-campaign", &[], "");
    assert_eq!(missing.status, 404);
    assert!(
        missing.body.contains("no-such-campaign"),
        "{}",
        missing.body
    );
    let missing = http(dash, "POST", "/rigs/no-such-rig/estop", &plain, &form);
    assert_eq!(missing.status, 404);
    assert!(missing.body.contains("no-such-rig"), "{}", missing.body);

    // The e-stop control, clicked as a user would, stops the rig.
    browser.goto(&format!("{base}/rigs"));
    let button = "button.estop[data-rig=\"rig-d\"]";
    wait_until("the e-stop control", Duration::from_secs(10), || {
        browser.attr(button, "data-rig").is_some()
    });
    browser.screenshot(&shots().join("rigs.png"));
    let fired_before = pulses(&log).len();
    let clicked = unix_ms();
    browser.click(button);
    assert!(browser.accept_dialog(), "the e-stop asks first");
    let accepted = unix_ms();
    wait_until(
        "the rigs page after the e-stop",
        Duration::from_secs(10),
        || {
            browser.current_url().ends_with("/rigs")
                && browser
                    .text("tr[data-rig=\"rig-d\"]")
                    .is_some_and(|t| t.contains("e-stopped by the operator"))
        },
    );
    browser.screenshot(&shots().join("rigs-estopped.png"));
    // No pulse after it: one already on the wire may land a few ms later.
    let watched = Instant::now();
    while watched.elapsed() < Duration::from_secs(3) {
        let late: Vec<(u64, f64)> = pulses(&log)
            .into_iter()
            .filter(|(t, _)| *t > accepted + 200)
            .collect();
        assert!(late.is_empty(), "pulses after the e-stop: {late:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
    let fired = pulses(&log);
    assert!(
        fired.len() >= fired_before,
        "{} < {fired_before}",
        fired.len()
    );
    eprintln!(
        "e-stop: clicked at {clicked}, dialog accepted at {accepted}, last pulse at {:?}",
        fired.last().map(|p| p.0)
    );
    // The trial is stored aborted with the reason; the campaign waits.
    let trials = result(&url, &id)["rig"]["trial_log"].clone();
    let aborted = trials
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["state"] == "aborted")
        .unwrap_or_else(|| panic!("no aborted trial: {trials}"));
    assert!(
        aborted["message"]
            .as_str()
            .unwrap()
            .contains("e-stopped by the operator"),
        "{aborted}"
    );
    let s = status(&url, &id).unwrap();
    assert_eq!(s["state"], "running", "{s}");
    assert!(
        s["message"].as_str().unwrap().contains("--reset-estop"),
        "{s}"
    );
    // The held rig shows no e-stop control any more, only how to go on.
    assert!(browser.attr(button, "data-rig").is_none());
    assert_eq!(pulses(&log).len(), fired.len(), "still nothing fired");
}

/// With tokens on, every page needs the operator token: none or a bad one
/// gets 401 and the login form, another role's 403; the login sets an
/// HttpOnly SameSite=Strict cookie that then opens the pages; a POST still
/// needs the CSRF value and the same origin.
#[test]
fn with_tokens_the_dashboard_needs_the_operator_token_and_a_csrf_value() {
    const OPERATOR: &str = "operator-token-0123456789";
    const WORKER: &str = "worker-token-0123456789ab";
    let redis = Redis::start();
    let dash = free_port();
    let coord = Coordinator::start_with_env(
        &redis,
        free_port(),
        &["--dashboard", &format!("127.0.0.1:{dash}")],
        &[
            ("TWINTUNE_OPERATOR_TOKEN", OPERATOR),
            ("TWINTUNE_WORKER_TOKEN", WORKER),
            ("TWINTUNE_RIG_TOKEN", "rig-token-0123456789abcdef"),
        ],
    );
    wait_until("the dashboard to listen", Duration::from_secs(20), || {
        std::net::TcpStream::connect(("127.0.0.1", dash)).is_ok()
    });
    let none = http(dash, "GET", "/", &[], "");
    assert_eq!(none.status, 401);
    assert!(
        none.body.contains("name=\"token\""),
        "the login form: {}",
        none.body
    );
    let bad = http(
        dash,
        "GET",
        "/rigs",
        &[("Cookie", "twintune_token=not-hex")],
        "",
    );
    assert_eq!(bad.status, 401, "a malformed token");
    let wrong = http(
        dash,
        "GET",
        "/",
        &[("Authorization", "Bearer wrong-token-wrong-token")],
        "",
    );
    assert_eq!(wrong.status, 401);
    let worker = format!("Bearer {WORKER}");
    let role = http(dash, "GET", "/", &[("Authorization", worker.as_str())], "");
    assert_eq!(role.status, 403, "a worker token: {}", role.body);
    let events = http(dash, "GET", "/events?page=index", &[], "");
    assert_eq!(events.status, 401, "the event stream needs the token too");

    let form = [("Content-Type", "application/x-www-form-urlencoded")];
    let refused = http(dash, "POST", "/login", &form, &format!("token={WORKER}"));
    assert_eq!(refused.status, 401);
    assert!(refused.header("set-cookie").is_none());
    let evil = [
        ("Content-Type", "application/x-www-form-urlencoded"),
        ("Origin", "http://evil.example"),
    ];
    assert_eq!(
        http(dash, "POST", "/login", &evil, &format!("token={OPERATOR}")).status,
        403
    );
    let login = http(dash, "POST", "/login", &form, &format!("token={OPERATOR}"));
    assert_eq!(login.status, 303, "{login:?}");
    let cookie = login.header("set-cookie").expect("a cookie").to_string();
    assert!(
        cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict"),
        "{cookie}"
    );
    let pair = cookie.split(';').next().unwrap().to_string();
    let with = [("Cookie", pair.as_str())];
    let page = http(dash, "GET", "/rigs", &with, "");
    assert_eq!(page.status, 200, "{}", page.body);
    let index = http(dash, "GET", "/", &with, "");
    assert_eq!(index.status, 200);
    let csrf = csrf_of(&index.body);

    // The cookie alone does not change state: the CSRF value is needed.
    let post = |headers: &[(&str, &str)], body: &str| {
        http(dash, "POST", "/campaigns/none/cancel", headers, body).status
    };
    let cookie_form = [
        ("Cookie", pair.as_str()),
        ("Content-Type", "application/x-www-form-urlencoded"),
    ];
    assert_eq!(post(&cookie_form, ""), 403);
    assert_eq!(
        post(&cookie_form, &format!("csrf={csrf}")),
        404,
        "past the checks: no such campaign"
    );
    let cross = [
        ("Cookie", pair.as_str()),
        ("Content-Type", "application/x-www-form-urlencoded"),
        ("Origin", "http://evil.example"),
    ];
    assert_eq!(post(&cross, &format!("csrf={csrf}")), 403);
    drop(coord);
}

/// `tune --dashboard`: the one-process run serves the same dashboard on
/// loopback, behind a per-run operator token written beside the results
/// (owner-only); anything but loopback is refused before anything runs.
#[test]
fn tune_serves_its_dashboard_with_a_token_file_and_refuses_a_public_address() {
    let dir = tempfile::tempdir().unwrap();
    // with the model check's panel, run on the rig while the workers search
    let config = twintune_tests::rig_campaign_with(
        dir.path(),
        "local",
        300,
        200,
        1,
        "method = \"bo\"\n[rig.confirm]\nrepeats = 1\nmax_repeats = 1\n\
         [rig.model_check]\npanel = 3\nrepeats = 2\ncenter = \"start\"\n\
         [loop]\nlaw = \"thermal\"\n",
    );
    // a collection with rests, on which the model fits the reading's drift
    // that the thermal law then runs; the model is tune's default twin, the
    // Preisach operator read through the sensor
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(
        &config,
        text.replace("[rig.collect]\n", "[rig.collect]\ndesign = \"rests\"\n")
            .replace(
                "[rig.train]\n",
                "[rig.train]\ntwin = \"preisach\"\nsensor = true\n",
            ),
    )
    .unwrap();
    let out = dir.path().join("out");
    let public = std::process::Command::new(twintune_bin())
        .args(["tune", "--config", config.to_str().unwrap()])
        .args(["--out", out.to_str().unwrap(), "--dashboard", "0.0.0.0:0"])
        .output()
        .unwrap();
    assert_eq!(public.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&public.stderr).contains("loopback"),
        "{}",
        String::from_utf8_lossy(&public.stderr)
    );

    let dash = free_port();
    let mut tune = Proc::spawn(
        "tune",
        std::process::Command::new(twintune_bin())
            .args(["tune", "--config", config.to_str().unwrap()])
            .args(["--out", out.to_str().unwrap(), "--workers", "1"])
            // 15 ms per control iteration: the run lasts some 20 s, not
            // the fraction of a second an unpaced one takes
            .args(["--time-scale", "200"])
            .args(["--dashboard", &format!("127.0.0.1:{dash}")]),
    );
    let token_file = out.join("dashboard-token");
    wait_until("the dashboard token file", Duration::from_secs(60), || {
        std::fs::read_to_string(&token_file).is_ok_and(|t| !t.trim().is_empty())
    });
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&token_file).unwrap().permissions().mode();
        assert_eq!(
            mode & 0o077,
            0,
            "the token file is the owner's only: {mode:o}"
        );
    }
    let token = std::fs::read_to_string(&token_file)
        .unwrap()
        .trim()
        .to_string();
    assert_eq!(http(dash, "GET", "/", &[], "").status, 401);
    let bearer = format!("Bearer {token}");
    wait_until(
        "the campaign on tune's dashboard",
        Duration::from_secs(60),
        || {
            let r = http(dash, "GET", "/", &[("Authorization", bearer.as_str())], "");
            assert_eq!(r.status, 200, "{}", r.body);
            r.body.contains("on local")
        },
    );
    wait_until("tune to finish", Duration::from_secs(300), || {
        tune.exited().is_some()
    });
    assert_eq!(tune.exited(), Some(Some(0)));
    // result.json reads the coordinator's state: the learning curve it
    // kept, and its confirm stage, whose chosen candidate's mean is the
    // final cost.
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap()).unwrap();
    assert_eq!(
        (&r["model"]["twin"], &r["model"]["sensor"]),
        (&serde_json::json!("preisach"), &serde_json::json!(true)),
        "{}",
        r["model"]
    );
    let curve = r["model"]["learning_curve"].as_array().unwrap();
    assert_eq!(curve.last().unwrap()["samples"], 300, "{curve:?}");
    let confirm = r["rig"]["confirm"].as_array().unwrap();
    let chosen: Vec<_> = confirm.iter().filter(|c| c["chosen"] == true).collect();
    assert_eq!(chosen.len(), 1, "{confirm:?}");
    assert_eq!(chosen[0]["mean"], r["rig"]["final_cost"], "{confirm:?}");
    assert_eq!(chosen[0]["params"], r["rig"]["final_params"]);
    // the validation trial beside the model's run of the same controller
    let cl = &r["model"]["closed_loop"];
    assert!(cl.is_object(), "{}", r["model"]);
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    for side in ["device", "model"] {
        let run = &cl[side];
        assert!(
            f(&run["cost"]).is_finite() && f(&run["cost"]) >= 0.0,
            "{cl}"
        );
        assert!(f(&run["plateau_end_error_um"]).is_finite(), "{cl}");
        assert!(run["events"].is_u64(), "{cl}");
        let share = &run["dead_zone_share"];
        assert!(
            share.is_null() || (0.0..=1.0).contains(&f(share)),
            "{side} dead-zone share in [0, 1]: {cl}"
        );
    }
    assert!(
        cl["device"]["dead_zone_share"].is_f64(),
        "the rig fired: {cl}"
    );
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs().max(1.0);
    assert!(close(
        f(&cl["cost_ratio"]),
        f(&cl["device"]["cost"]) / f(&cl["model"]["cost"])
    ));
    assert!(close(
        f(&cl["event_ratio"]),
        f(&cl["device"]["events"]) / f(&cl["model"]["events"])
    ));
    // the trial is the campaign's validation trial, and its J is the
    // validated cost
    assert_eq!(cl["device"]["cost"], r["rig"]["validated_cost"], "{cl}");
    assert_eq!(
        cl["iterations"], r["rig"]["validated"]["iterations"],
        "{cl}"
    );
    assert!(cl["reference"].as_str().is_some_and(|s| !s.is_empty()));

    // the model check: each of the 3 controllers twice on the rig, once on
    // the model, the figures formed from those runs, the runs in rig.time
    let mc = &r["model"]["check"];
    assert_eq!(mc["center"], "start", "{mc}");
    assert_eq!(
        (mc["runs_planned"].as_u64(), mc["runs_finished"].as_u64()),
        (Some(6), Some(6)),
        "{mc}"
    );
    let controllers = mc["controllers"].as_array().unwrap();
    assert_eq!(controllers.len(), 3, "{mc}");
    let params = |v: &serde_json::Value| -> Vec<f64> {
        [
            "kp_c", "ki_c", "kp_e", "ki_e", "eps_c", "eps_e", "sigma_c", "sigma_e",
        ]
        .iter()
        .map(|k| f(&v[k]))
        .collect()
    };
    let start = twintune_control::ControllerParams::paper_simulated()
        .values()
        .to_vec();
    for (i, c) in controllers.iter().enumerate() {
        assert_eq!(c["index"], i, "{c}");
        let runs = c["device_runs"].as_array().unwrap();
        assert_eq!(runs.len(), 2, "{c}");
        let mean = runs.iter().map(|r| f(&r["cost"])).sum::<f64>() / 2.0;
        assert!(close(f(&c["device_cost"]), mean), "{c}");
        assert!(
            close(f(&c["cost_ratio"]), mean / f(&c["model_cost"])),
            "{c}"
        );
        assert_eq!(c["model_run"]["iterations"], 200, "{c}");
    }
    let p0 = params(&controllers[0]["params"]);
    assert!(
        p0.iter().zip(start).all(|(a, b)| close(*a, b)),
        "controller 0 is P[0]: {p0:?}"
    );
    assert_ne!(controllers[1]["params"], controllers[2]["params"]);
    let s = &mc["summary"];
    assert_eq!(
        (s["controllers"].as_u64(), s["device_runs"].as_u64()),
        (Some(3), Some(6)),
        "{s}"
    );
    assert!(
        (-1.0..=1.0).contains(&f(&s["cost_rank_correlation"])),
        "{s}"
    );
    let panel_iterations: u64 = controllers
        .iter()
        .flat_map(|c| c["device_runs"].as_array().unwrap())
        .map(|r| r["iterations"].as_u64().unwrap())
        .sum();
    assert_eq!(panel_iterations, 6 * 200);
    assert!(
        r["rig"]["time"]["trial_iterations"].as_u64().unwrap() >= panel_iterations + 200,
        "the panel's runs are rig time: {}",
        r["rig"]["time"]
    );

    // the delivered controller, as a params file that names its law and
    // the drift the campaign measured: a re-run with `simulate --params`
    // and no --law runs that law with that drift
    assert_eq!(r["optimize"]["law"], "thermal");
    let drift = &r["optimize"]["drift"];
    assert!(
        drift["um_per_v2"].as_f64().is_some_and(|q| q != 0.0),
        "the model fitted the rests' drift and the campaign ran it: {}",
        r["optimize"]
    );
    let controller = out.join("controller.toml");
    let text = std::fs::read_to_string(&controller).unwrap();
    let file: toml::Table = text.parse().unwrap();
    assert_eq!(file["law"].as_str(), Some("thermal"), "{text}");
    for k in ["decay", "um_per_v2"] {
        assert_eq!(
            file["drift"][k].as_float(),
            drift[k].as_f64(),
            "{k} in {text}"
        );
    }
    for (k, v) in r["rig"]["final_params"].as_object().unwrap() {
        assert_eq!(file[k].as_float(), v.as_f64(), "{k} in {text}");
    }
    assert_eq!(
        file.len(),
        10,
        "the law, its drift and its 8 parameters: {text}"
    );
    let sim = std::process::Command::new(twintune_bin())
        .args(["simulate", "--params", controller.to_str().unwrap()])
        .args(["--iterations", "50", "--json"])
        .output()
        .unwrap();
    assert!(
        sim.status.success(),
        "{}",
        String::from_utf8_lossy(&sim.stderr)
    );
    let sim: serde_json::Value = serde_json::from_slice(&sim.stdout).unwrap();
    assert_eq!(sim["law"], "thermal", "{sim}");
    assert_eq!(sim["params"], r["rig"]["final_params"], "{sim}");
    let other = std::process::Command::new(twintune_bin())
        .args(["simulate", "--params", controller.to_str().unwrap()])
        .args(["--law", "paper", "--iterations", "50"])
        .output()
        .unwrap();
    assert_eq!(
        other.status.code(),
        Some(2),
        "a contradicting --law is refused"
    );
    assert!(
        String::from_utf8_lossy(&other.stderr).contains("tuned under the thermal law"),
        "{}",
        String::from_utf8_lossy(&other.stderr)
    );
}
