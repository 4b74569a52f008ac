//! Writes the made-up, fully populated campaign the tests use as a report,
//! to look at: `cargo run -p twintune-report --example synthetic -- OUT.html
//! [OPTIMISERS EVALUATIONS PARAMS]`.

// synthetic.rs names the data types by `crate::` paths.
use twintune_report::{
    ClosedLoop, ClosedLoopRun, Comparison, ModelValidation, OptimizerHistory, ReportData, Run,
    Series, TradeoffPoint,
};

#[path = "../src/render/synthetic.rs"]
#[allow(dead_code)]
mod synthetic;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = args
        .first()
        .ok_or("usage: synthetic OUT.html [OPTIMISERS EVALUATIONS PARAMS]")?;
    let number = |i: usize, default: usize| -> Result<usize, String> {
        args.get(i).map_or(Ok(default), |s| {
            s.parse().map_err(|e| format!("argument {i} ({s}): {e}"))
        })
    };
    let data = synthetic::campaign(number(1, 40)?, number(2, 5000)?, number(3, 8)?);
    twintune_report::write_report(&data, std::path::Path::new(out))?;
    println!("{out}: {} bytes", std::fs::metadata(out)?.len());
    Ok(())
}
