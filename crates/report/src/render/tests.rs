use super::*;
use crate::render::synthetic::campaign;

/// The sections that hold a figure, by id.
const FIGURE_SECTIONS: [&str; 10] = [
    "fig3", "model", "fig7", "tradeoff", "fig8", "fig9", "fig10", "fig11", "fig12", "fig13",
];

/// The HTML of one section, by id.
fn section<'a>(page: &'a str, id: &str) -> &'a str {
    let start = page
        .find(&format!("<section id=\"{id}\">"))
        .unwrap_or_else(|| panic!("no section {id}"));
    let end = page[start..].find("</section>").expect("section closed") + start;
    &page[start..end]
}

fn count(page: &str, needle: &str) -> usize {
    page.matches(needle).count()
}

#[test]
fn a_full_report_has_every_section_in_order_and_one_svg_per_figure() {
    let page = render_html(&campaign(5, 300, 6)).unwrap();
    let mut last = 0;
    for spec in &SECTIONS {
        let at = page
            .find(&escape(spec.heading))
            .unwrap_or_else(|| panic!("heading {:?} missing", spec.heading));
        assert!(at > last, "heading {:?} out of order", spec.heading);
        last = at;
    }
    for id in FIGURE_SECTIONS {
        assert_eq!(
            count(section(&page, id), "<svg"),
            1,
            "section {id} has one figure"
        );
    }
    assert_eq!(count(&page, "<svg"), FIGURE_SECTIONS.len());
    assert!(
        !page.contains("not available in this run"),
        "a full campaign leaves nothing out"
    );
}

#[test]
fn every_opened_svg_table_and_section_is_closed() {
    let page = render_html(&campaign(5, 300, 6)).unwrap();
    for tag in ["svg", "table", "section", "figure", "tr", "main", "html"] {
        let opened = count(&page, &format!("<{tag} ")) + count(&page, &format!("<{tag}>"));
        assert!(opened > 0, "no <{tag}> in the page");
        assert_eq!(
            opened,
            count(&page, &format!("</{tag}>")),
            "<{tag}> opened and closed"
        );
    }
}

#[test]
fn the_page_references_nothing_on_the_network() {
    let page = render_html(&campaign(5, 300, 6)).unwrap();
    let without_namespace = page.replace("xmlns=\"http://www.w3.org/2000/svg\"", "");
    assert!(!without_namespace.contains("http://"));
    assert!(!without_namespace.contains("https://"));
    assert!(!page.contains("<script"), "no script is needed");
    assert!(!page.contains("<link"), "no stylesheet is fetched");
}

#[test]
fn an_empty_report_renders_and_says_what_is_missing() {
    let page = render_html(&ReportData::default()).unwrap();
    for id in FIGURE_SECTIONS {
        assert!(
            section(&page, id).contains("not available in this run: "),
            "section {id} says it is not available"
        );
    }
    for id in ["comparison", "phases"] {
        assert!(
            section(&page, id).contains("not available in this run: "),
            "section {id} says it is not available"
        );
    }
    assert_eq!(count(&page, "<svg"), 0);
    assert!(
        page.contains("<h1>twintune report</h1>"),
        "an untitled report gets a title"
    );
}

#[test]
fn present_but_empty_data_is_not_available_rather_than_an_error() {
    let data = ReportData {
        crystal_curves: vec![crate::Series {
            label: "200 V".into(),
            points: vec![],
        }],
        model: Some(ModelValidation::default()),
        param_names: vec!["Kp,E".into()],
        optimizers: vec![OptimizerHistory {
            name: "chain-0".into(),
            best_cost: vec![f64::NAN],
            best_params: vec![],
        }],
        surrogate_run: Some(Run::default()),
        rig_runs: vec![Run::default()],
        random_reference_run: Some(Run::default()),
        ..ReportData::default()
    };
    let page = render_html(&data).unwrap();
    for id in FIGURE_SECTIONS {
        assert!(
            section(&page, id).contains("not available in this run: "),
            "section {id} says it is not available"
        );
    }
}

#[test]
fn text_from_the_data_is_escaped() {
    let mut data = campaign(2, 10, 2);
    data.title = "<b>&".into();
    data.summary = vec!["rig <i>".into()];
    data.optimizers[0].name = "chain<0>".into();
    data.comparison[0].quantity = "a & b".into();
    let page = render_html(&data).unwrap();
    assert!(page.contains("<title>&lt;b&gt;&amp;</title>"));
    assert!(page.contains("<h1>&lt;b&gt;&amp;</h1>"));
    assert!(page.contains("<li>rig &lt;i&gt;</li>"));
    assert!(page.contains("chain&lt;0&gt;"));
    assert!(page.contains("a &amp; b"));
    assert!(!page.contains("<b>") && !page.contains("<i>") && !page.contains("chain<0>"));
}

#[test]
fn write_report_leaves_the_report_and_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("report.html");
    std::fs::write(&path, "an older report").unwrap();
    let data = campaign(3, 50, 4);
    write_report(&data, &path).unwrap();
    assert_eq!(
        std::fs::read_to_string(&path).unwrap(),
        render_html(&data).unwrap()
    );
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        names,
        vec![std::ffi::OsString::from("report.html")],
        "no temporary file is left"
    );
}

#[test]
fn write_report_to_an_unwritable_path_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("no-such-dir").join("report.html");
    let err = write_report(&ReportData::default(), &path).unwrap_err();
    assert!(matches!(err, ReportError::Write { .. }));
    assert!(
        err.to_string().contains(&path.display().to_string()),
        "{err}"
    );
    assert!(err.to_string().starts_with("writing report "), "{err}");

    // A directory where the file should go: the rename fails, and the
    // temporary file does not stay behind.
    let taken = dir.path().join("taken");
    std::fs::create_dir(&taken).unwrap();
    std::fs::write(taken.join("x"), "").unwrap();
    let err = write_report(&ReportData::default(), &taken).unwrap_err();
    assert!(
        err.to_string().contains(&taken.display().to_string()),
        "{err}"
    );
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, vec![std::ffi::OsString::from("taken")]);
}

#[test]
fn a_large_campaign_stays_under_two_megabytes() {
    let data = campaign(40, 5000, 8);
    let page = render_html(&data).unwrap();
    assert!(page.len() < 2_000_000, "{} bytes", page.len());
    assert!(section(&page, "fig7").contains("refine (rig)"));
    // The parameter panels, one per name.
    for name in &data.param_names {
        assert!(
            section(&page, "fig8").contains(&escape(name)),
            "panel {name}"
        );
    }
}

#[test]
fn many_chains_get_a_log_cost_axis() {
    let page = render_html(&campaign(40, 5000, 8)).unwrap();
    let fig7 = section(&page, "fig7");
    assert!(
        fig7.contains(">\n1e6\n<") && fig7.contains(">\n1e7\n<"),
        "the cost axis labels powers of ten"
    );
}

#[test]
fn the_model_section_shows_the_validation_trial_beside_the_model() {
    let mut data = campaign(5, 300, 6);
    let page = render_html(&data).unwrap();
    assert!(
        section(&page, "model")
            .contains("J 20887 / 19950 (1.05); events 91 / 88 (1.03); dead zone 31 % / 58 %"),
        "{}",
        section(&page, "model")
    );
    // without the figures the row is there with a dash
    data.model.as_mut().unwrap().closed_loop = None;
    let page = render_html(&data).unwrap();
    assert!(section(&page, "model").contains("closed loop, validation trial"));
    assert!(!section(&page, "model").contains("dead zone 31 %"));
}

#[test]
fn the_model_section_names_the_twin() {
    let mut data = campaign(5, 300, 6);
    let page = render_html(&data).unwrap();
    assert!(section(&page, "model").contains("preset paper"));
    assert!(!section(&page, "model").contains("Preisach"));
    // a Preisach twin has no network, so no preset is shown for it
    let m = data.model.as_mut().unwrap();
    m.twin = "preisach".into();
    m.sensor = true;
    let page = render_html(&data).unwrap();
    let model = section(&page, "model");
    assert!(model.contains("Preisach twin"), "{model}");
    assert!(!model.contains("preset paper"), "{model}");
    assert!(model.contains("read through the sensor"), "{model}");
}

#[test]
fn the_model_section_shows_the_model_checks_medians() {
    use twintune_control::ControllerParams;
    use twintune_control::check::{controller_check, summarise};
    let run = |cost: f64, dead: u64| crate::check_run(cost, dead, 10);
    let p = ControllerParams::paper_simulated();
    // rig / model J 1.1, 1.2, 1.3 (median 1.2); events 1; dead zone 40 % on
    // the rig, 10 % on the model; the rig orders the panel as the model
    let controllers: Vec<_> = [1.1, 1.2, 1.3]
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let m = 1000.0 * (i + 1) as f64;
            controller_check(i, p.clone(), run(m, 1), vec![run(m * r, 4)], 0.5)
        })
        .collect();
    let mut data = campaign(5, 300, 6);
    let mut check = crate::PanelCheck {
        center: "optimum".into(),
        summary: Some(summarise(&controllers)),
        controllers,
        runs_planned: 3,
        ..Default::default()
    };
    data.model.as_mut().unwrap().check = Some(check.clone());
    let page = render_html(&data).unwrap();
    let want = "3 controllers around the optimum, 3 rig runs: J 1.20, events 1.00; dead zone 40 % / 10 %; Spearman ρ of J 1.00; 3/3 runs pass";
    assert!(
        section(&page, "model").contains(want),
        "{}",
        section(&page, "model")
    );
    check.summary = None;
    assert_eq!(
        crate::panel_check_line(&check),
        "no finished rig run of the 3 planned"
    );
}
