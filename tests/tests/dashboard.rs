//! The browser dashboard (`web/`, served by `clarity-server` at `/`) in real headless Chromium,
//! driven through the DevTools protocol: a mission is created through the form (a refusal shows
//! next to the field it names), a fleet is launched, paused, resumed and stopped from the page, the
//! clarity layer is seen to change on screen, the scrubber replays the past, and any console error
//! fails the test. A second test measures that the page keeps up with a 40 × 40 grid and 10 drones
//! at ≥ 5 steps per wall second without growing its memory (`--ignored` for the 2-minute run; a
//! 20-second run is part of the normal suite).
//!
//! Chromium is Debian's (`/usr/bin/chromium`; `.ci/run` installs it), or `CLARITY_CHROMIUM`.
//! Screenshots and the performance figures go to `target/dashboard-artifacts/`.

use clarity_server::api::{
    AgentCredentials, ClockSpec, FleetView, GridInfo, MapView, MissionStatus, MissionView,
    ProcessState,
};
use clarity_server::estimator::Assimilation;
use clarity_tests::{small_scenario, start_server};
use headless_chrome::browser::tab::point::Point;
use headless_chrome::protocol::cdp::types::Event;
use headless_chrome::protocol::cdp::{HeapProfiler, Log, Page, Performance, Runtime};
use headless_chrome::{Browser, LaunchOptions, Tab};
use serde_json::{Value, json};
use std::ffi::OsStr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// One browser test at a time: each runs a server, a fleet and Chromium on a 2-core machine.
static BROWSER: Mutex<()> = Mutex::new(());

fn chromium() -> PathBuf {
    std::env::var_os("CLARITY_CHROMIUM")
        .map_or_else(|| PathBuf::from("/usr/bin/chromium"), PathBuf::from)
}

/// `target/dashboard-artifacts/`, next to the profile folder this test runs from.
fn artifacts() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let target = exe
        .ancestors()
        .nth(3)
        .ok_or_else(|| anyhow::anyhow!("{} is not in target/<profile>/deps", exe.display()))?;
    let dir = target.join("dashboard-artifacts");
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}

/// What the page wrote to its console that counts as an error.
#[derive(Debug, Clone)]
struct ConsoleError {
    source: String,
    text: String,
    url: String,
}

/// A dashboard page in a fresh headless Chromium.
struct Dashboard {
    tab: Arc<Tab>,
    errors: Arc<Mutex<Vec<ConsoleError>>>,
    dir: PathBuf,
    prefix: String,
    // Dropped last: closing the browser ends the tab.
    _browser: Browser,
}

impl Dashboard {
    fn open(url: &str, prefix: &str) -> anyhow::Result<Self> {
        let path = chromium();
        anyhow::ensure!(
            path.is_file(),
            "{} not found: install Debian's chromium (apt-get install chromium), or set CLARITY_CHROMIUM",
            path.display()
        );
        // The machine's closed network: no background connections, no first-run, no sync.
        let args: Vec<&OsStr> = [
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-gpu",
        ]
        .iter()
        .map(OsStr::new)
        .collect();
        // headless_chrome passes --headless, --no-sandbox and a new --user-data-dir (a temporary
        // folder) itself.
        let options = LaunchOptions::default_builder()
            .path(Some(path))
            .headless(true)
            .sandbox(false)
            .window_size(Some((1600, 1000)))
            .idle_browser_timeout(Duration::from_secs(600))
            .args(args)
            .build()?;
        let browser = Browser::new(options)?;
        let tab = browser.new_tab()?;
        tab.set_default_timeout(Duration::from_secs(60));
        let errors = Arc::new(Mutex::new(Vec::new()));
        let sink = errors.clone();
        tab.add_event_listener(Arc::new(move |event: &Event| {
            let e = match event {
                Event::RuntimeConsoleAPICalled(e)
                    if matches!(
                        e.params.Type,
                        Runtime::ConsoleAPICalledEventTypeOption::Error
                            | Runtime::ConsoleAPICalledEventTypeOption::Assert
                    ) =>
                {
                    let text = e
                        .params
                        .args
                        .iter()
                        .map(|a| {
                            a.value
                                .as_ref()
                                .map(|v| v.to_string())
                                .or_else(|| a.description.clone())
                                .unwrap_or_default()
                        })
                        .collect::<Vec<_>>()
                        .join(" ");
                    ConsoleError {
                        source: "console".into(),
                        text,
                        url: String::new(),
                    }
                }
                Event::RuntimeExceptionThrown(e) => {
                    let d = &e.params.exception_details;
                    ConsoleError {
                        source: "exception".into(),
                        text: d
                            .exception
                            .as_ref()
                            .and_then(|x| x.description.clone())
                            .unwrap_or_else(|| d.text.clone()),
                        url: d.url.clone().unwrap_or_default(),
                    }
                }
                Event::LogEntryAdded(e) if e.params.entry.level == Log::LogEntryLevel::Error => {
                    ConsoleError {
                        source: format!("{:?}", e.params.entry.source),
                        text: e.params.entry.text.clone(),
                        url: e.params.entry.url.clone().unwrap_or_default(),
                    }
                }
                _ => return,
            };
            if let Ok(mut v) = sink.lock() {
                v.push(e);
            }
        }))?;
        tab.enable_runtime()?;
        tab.enable_log()?;
        tab.navigate_to(url)?.wait_until_navigated()?;
        let d = Self {
            tab,
            errors,
            dir: artifacts()?,
            prefix: prefix.into(),
            _browser: browser,
        };
        d.wait_for(
            "the dashboard starts",
            30,
            "return !!window.clarity && document.readyState === 'complete'",
        )?;
        Ok(d)
    }

    /// Runs `body` (the body of an async JS function) and returns its result through JSON.
    fn eval(&self, body: &str) -> anyhow::Result<Value> {
        let js = format!("(async () => JSON.stringify(await (async () => {{ {body} }})()))()");
        let r = self.tab.evaluate(&js, true)?;
        match r.value {
            Some(Value::String(s)) => Ok(serde_json::from_str(&s)?),
            Some(Value::Null) | None if r.Type == Runtime::RemoteObjectType::Undefined => {
                Ok(Value::Null)
            }
            _ => anyhow::bail!(
                "evaluating `{body}` failed: {}",
                r.description.unwrap_or_else(|| format!("{:?}", r.value))
            ),
        }
    }

    /// Polls `body` until it returns something truthy (not null, false, 0 or ""), and returns it.
    fn wait_for(&self, what: &str, seconds: u64, body: &str) -> anyhow::Result<Value> {
        let until = Instant::now() + Duration::from_secs(seconds);
        loop {
            let v = self.eval(body)?;
            let truthy = match &v {
                Value::Null | Value::Bool(false) => false,
                Value::Number(n) => n.as_f64() != Some(0.0),
                Value::String(s) => !s.is_empty(),
                _ => true,
            };
            if truthy {
                return Ok(v);
            }
            if Instant::now() >= until {
                let state = self
                    .eval("return window.clarity ? clarity.debug() : null")
                    .unwrap_or(Value::Null);
                let _ = self.screenshot(&format!("timeout-{}", what.replace(' ', "-")));
                anyhow::bail!(
                    "timed out after {seconds} s waiting until {what}; page state: {state}"
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn debug(&self) -> anyhow::Result<Value> {
        self.eval("return clarity.debug()")
    }

    /// Clicks an element the way a script's `el.click()` does (a trusted mouse click is used for
    /// the map, where the position matters).
    fn click(&self, selector: &str) -> anyhow::Result<()> {
        let sel = serde_json::to_string(selector)?;
        let found = self.eval(&format!(
            "const e = document.querySelector({sel}); if (!e) return false; e.click(); return true"
        ))?;
        anyhow::ensure!(found == Value::Bool(true), "no element {selector}");
        Ok(())
    }

    /// Sets form controls by id as typing would (an `input` and a `change` event each).
    fn set(&self, fields: &[(&str, String)]) -> anyhow::Result<()> {
        let fields = serde_json::to_string(
            &fields
                .iter()
                .map(|(k, v)| json!([k, v]))
                .collect::<Vec<_>>(),
        )?;
        let missing = self.eval(&format!(
            "const missing = [];
             for (const [id, v] of {fields}) {{
               const e = document.getElementById(id);
               if (!e) {{ missing.push(id); continue; }}
               e.value = v;
               e.dispatchEvent(new Event('input', {{bubbles: true}}));
               e.dispatchEvent(new Event('change', {{bubbles: true}}));
             }}
             return missing"
        ))?;
        anyhow::ensure!(missing == json!([]), "no form controls {missing}");
        Ok(())
    }

    fn screenshot(&self, name: &str) -> anyhow::Result<PathBuf> {
        let png = self.tab.capture_screenshot(
            Page::CaptureScreenshotFormatOption::Png,
            None,
            None,
            true,
        )?;
        let path = self.dir.join(format!("{}-{name}.png", self.prefix));
        std::fs::write(&path, png)?;
        Ok(path)
    }

    /// The field canvas as it is on screen, averaged over 64 × 48 blocks (RGB), with the step the
    /// page says it shows, read in the same instant.
    fn field(&self) -> anyhow::Result<Field> {
        let v = self.eval(
            "const c = document.getElementById('map-field');
             const W = c.width, H = c.height, BX = 64, BY = 48;
             const d = c.getContext('2d').getImageData(0, 0, W, H).data;
             const blocks = [];
             for (let by = 0; by < BY; by++) for (let bx = 0; bx < BX; bx++) {
               let r = 0, g = 0, b = 0, n = 0;
               const x0 = Math.floor(bx * W / BX), x1 = Math.floor((bx + 1) * W / BX);
               const y0 = Math.floor(by * H / BY), y1 = Math.floor((by + 1) * H / BY);
               for (let y = y0; y < y1; y += 2) for (let x = x0; x < x1; x += 2) {
                 const o = 4 * (y * W + x); r += d[o]; g += d[o + 1]; b += d[o + 2]; n++;
               }
               blocks.push(Math.round(r / n), Math.round(g / n), Math.round(b / n));
             }
             return {shown: clarity.debug().shown, blocks}",
        )?;
        let blocks = v["blocks"]
            .as_array()
            .ok_or_else(|| anyhow::anyhow!("no pixels: {v}"))?
            .iter()
            .map(|x| x.as_u64().unwrap_or(0) as u8)
            .collect();
        Ok(Field {
            step: v["shown"]["step"].as_u64(),
            layer: v["shown"]["layer"].as_str().map(str::to_string),
            blocks,
        })
    }

    /// Console errors so far, but for the ones `expected` accepts.
    fn unexpected_errors(&self, expected: impl Fn(&ConsoleError) -> bool) -> Vec<ConsoleError> {
        self.errors
            .lock()
            .map(|v| v.iter().filter(|e| !expected(e)).cloned().collect())
            .unwrap_or_default()
    }

    fn metrics(
        &self,
        collect_garbage: bool,
    ) -> anyhow::Result<std::collections::HashMap<String, f64>> {
        if collect_garbage {
            self.tab.call_method(HeapProfiler::CollectGarbage(None))?;
        }
        let m = self.tab.call_method(Performance::GetMetrics(None))?;
        Ok(m.metrics.into_iter().map(|m| (m.name, m.value)).collect())
    }
}

/// The field layer on screen at one moment.
struct Field {
    step: Option<u64>,
    layer: Option<String>,
    blocks: Vec<u8>,
}

impl Field {
    /// The fraction of blocks whose colour differs by more than 6/255 in some channel.
    fn changed(&self, other: &Field) -> f64 {
        let n = self.blocks.len() / 3;
        let changed = self
            .blocks
            .chunks(3)
            .zip(other.blocks.chunks(3))
            .filter(|(a, b)| a.iter().zip(*b).any(|(x, y)| x.abs_diff(*y) > 6))
            .count();
        changed as f64 / n.max(1) as f64
    }
}

/// The whole dashboard flow of issue 7 on a small thesis mission under an accelerated clock.
#[test]
fn the_dashboard_sets_up_flies_and_replays_a_mission_in_chromium() -> anyhow::Result<()> {
    let _one = BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let server = start_server()?;
    let admin = server.admin()?;
    let dash = Dashboard::open(&format!("{}/", server.url), "flow")?;
    let scenario = small_scenario(1_800.0, true)?;
    let factor = 10.0;

    // The token goes in the header field; the form starts from the demo's defaults.
    dash.set(&[("token", server.admin_token.clone())])?;
    dash.click("#new-mission")?;
    dash.wait_for(
        "the form opens",
        10,
        "return !document.getElementById('setup').hidden",
    )?;
    let [w, h] = scenario.domain.size();
    let m = &scenario.model;
    let mut fields = vec![
        ("f-name", "dashboard test".to_string()),
        ("f-duration", scenario.duration.to_string()),
        ("f-dt", scenario.sample_period.to_string()),
        ("f-width", w.to_string()),
        ("f-height", h.to_string()),
        ("f-dx", scenario.cell[0].to_string()),
        ("f-dy", scenario.cell[1].to_string()),
        ("f-tkind", "matern12".into()),
        ("f-sigma", m.temporal.sigma().to_string()),
        ("f-lt", (m.temporal.lengthscale() / 60.0).to_string()),
        ("f-skind", "matern12".into()),
        ("f-ls", (m.spatial.lengthscale() / 1000.0).to_string()),
        ("f-noise", m.noise_std.to_string()),
        ("f-target", scenario.target.to_string()),
        ("f-base-x", (w / 2.0).to_string()),
        ("f-base-y", (0.05 * h).to_string()),
        ("f-scenario", "thesis".into()),
        ("f-seed", "7".into()),
        ("f-clock", "accelerated".into()),
        ("f-factor", factor.to_string()),
        // The old update, so the mission panel must mark it over-confident.
        ("f-assimilation", "white".into()),
    ];
    dash.set(&fields)?;
    // The demo's no-fly zone (centre 8.5, 3.8 km) is left in: it lies outside this 4 × 3 km
    // domain, and the server's refusal must show next to that zone's centre.
    dash.click("#setup-submit")?;
    let note = dash.wait_for(
        "the refusal shows next to the zone's centre",
        15,
        "const e = document.querySelector('.field-error[data-for=\"safety.no_fly[0].center\"]');
         if (!e) return null;
         const row = e.closest('.row.zone');
         const bad = [...document.querySelectorAll('[data-path=\"safety.no_fly[0].center\"]')]
           .every((i) => i.classList.contains('invalid'));
         return {text: e.textContent, inRow: !!row, bad, open: !document.getElementById('setup').hidden}",
    )?;
    assert_eq!(note["inRow"], true, "{note}");
    assert_eq!(note["bad"], true, "{note}");
    assert_eq!(
        note["open"], true,
        "the form stays open on a refusal: {note}"
    );
    dash.screenshot("1-form-refused")?;
    let list: Vec<MissionView> = admin.get("/api/missions")?;
    assert!(list.is_empty(), "a refused mission was created");

    // The scenario's zone instead.
    let clarity_sim::scenario::Zone::Circle { center, radius_m } = &scenario.zones[0] else {
        anyhow::bail!("small_scenario's zone is a circle");
    };
    dash.eval(&format!(
        "const inputs = document.querySelectorAll('#f-zones .row.zone input');
         [{}, {}, {}].forEach((v, i) => {{ inputs[i].value = v; }});
         return true",
        center[0], center[1], radius_m
    ))?;

    // A target above what one dwelling drone holds (q∞ = 0.969 for the thesis model): the
    // mission is made, the form stays open with the warning next to the target, and "delete it
    // and edit" removes it again.
    dash.set(&[("f-target", "0.99".into())])?;
    dash.click("#setup-submit")?;
    let warned = dash.wait_for(
        "the feasibility warning shows next to the target",
        20,
        "const e = document.querySelector('.field-warning[data-for=\"target.default\"]');
         const box = document.getElementById('setup-feasibility');
         return e && !box.hidden ? {text: e.textContent, box: box.textContent,
           warned: document.getElementById('f-target').classList.contains('warned'),
           open: !document.getElementById('setup').hidden} : null",
    )?;
    assert_eq!(warned["open"], true, "{warned}");
    assert_eq!(warned["warned"], true, "{warned}");
    let text = warned["text"].as_str().unwrap_or_default();
    assert!(text.contains("0.990") && text.contains("0.969"), "{warned}");
    assert!(
        warned["box"].as_str().unwrap_or_default().contains("q∞"),
        "{warned}"
    );
    let list: Vec<MissionView> = admin.get("/api/missions")?;
    assert_eq!(list.len(), 1, "the mission with a warning was created");
    dash.screenshot("1b-form-feasibility-warning")?;
    dash.click("#setup-discard")?;
    dash.wait_for(
        "the warned mission is deleted and the form is editable again",
        15,
        "return document.getElementById('setup-feasibility').hidden
           && !document.querySelector('.field-warning')
           && !document.getElementById('setup-submit').hidden",
    )?;
    let list: Vec<MissionView> = admin.get("/api/missions")?;
    assert!(list.is_empty(), "the warned mission was not deleted");
    dash.set(&[("f-target", scenario.target.to_string())])?;
    dash.click("#setup-submit")?;
    let id = dash
        .wait_for(
            "the mission is created and shown",
            20,
            "const d = clarity.debug();
             return document.getElementById('setup').hidden && d.mission !== null && d.shown ? d.mission : null",
        )?
        .as_u64()
        .ok_or_else(|| anyhow::anyhow!("no mission id"))?;
    // The mission panel shows its feasibility report (no warnings: 0.7 < q∞).
    dash.wait_for(
        "the mission panel shows the feasibility report",
        10,
        "const e = document.getElementById('feasibility');
         return !e.hidden && e.textContent.includes('q∞') && !e.querySelector('.feasibility-warning')",
    )?;
    // The mission panel names the assimilation the form sent, and marks `white`.
    let shown = dash.wait_for(
        "the mission panel shows the assimilation",
        10,
        "const e = document.getElementById('mission-assimilation');
         return e && document.getElementById('mission-info').contains(e)
           ? {text: e.textContent, warned: e.classList.contains('assimilation-warning')} : null",
    )?;
    assert_eq!(
        shown["text"], "assimilation: white (over-confident off the grid)",
        "{shown}"
    );
    assert_eq!(shown["warned"], true, "{shown}");
    let view: MissionView = admin.get(&format!("/api/missions/{id}"))?;
    assert!(view.feasibility.warnings.is_empty(), "{view:?}");
    assert_eq!(view.spec.assimilation, Assimilation::White);
    assert_eq!(view.steps_refused, 0);
    let spec = &view.spec;
    let expected = scenario.mission_spec(7, 50.0, ClockSpec::Accelerated { factor });
    let corners = |d: &clarity_server::grid::DomainSpec| [d.x0_m, d.y0_m, d.width_m, d.height_m];
    assert_eq!(corners(&spec.domain), corners(&expected.domain));
    assert_eq!(spec.grid, expected.grid);
    assert_eq!(
        spec.model, expected.model,
        "the kernel went through the form's units"
    );
    assert_eq!(spec.safety.no_fly, expected.safety.no_fly);
    assert_eq!(spec.safety.base, expected.safety.base);
    assert_eq!(spec.clock, expected.clock);
    assert_eq!(spec.duration_s, expected.duration_s);
    assert_eq!(
        spec.source.as_ref().map(|s| (s.scenario.as_str(), s.seed)),
        Some(("thesis", 7))
    );

    // Launch 3 drones from the page, after a confirmation that lists them.
    fields.clear();
    dash.set(&[
        ("fleet-count", "3".into()),
        ("fleet-controller", "direct".into()),
    ])?;
    dash.click("#fleet-launch")?;
    let items = dash.wait_for(
        "the launch asks for confirmation",
        10,
        "const m = document.getElementById('confirm');
         return m.hidden ? null : [...m.querySelectorAll('li')].map((li) => li.textContent)",
    )?;
    let items: Vec<String> = serde_json::from_value(items)?;
    assert_eq!(items.len(), 3, "{items:?}");
    assert!(
        items[2].contains("new agent #2") && items[2].contains("direct"),
        "{items:?}"
    );
    dash.screenshot("2-launch-confirm")?;
    dash.click("#confirm-ok")?;
    dash.wait_for(
        "3 drones fly and the table shows them",
        60,
        "const s = clarity.state;
         return s.agents.length === 3 && s.agents.every((a) => a.status === 'active' && a.telemetry)
           && document.querySelectorAll('#fleet-table tbody tr').length === 3
           && [...document.querySelectorAll('#fleet-table .c-state')].every((e) => e.textContent === 'active')",
    )?;

    // The clarity layer changes on screen as the drones measure.
    let first = dash.field()?;
    let s0 = first
        .step
        .ok_or_else(|| anyhow::anyhow!("no field drawn"))?;
    assert_eq!(first.layer.as_deref(), Some("clarity"));
    dash.wait_for(
        "20 more steps are drawn",
        60,
        &format!("return clarity.debug().drawnStep >= {}", s0 + 20),
    )?;
    let later = dash.field()?;
    let moved = first.changed(&later);
    assert!(
        moved > 0.02,
        "the clarity layer barely changed on screen: {:.1}% of the map",
        100.0 * moved
    );
    dash.screenshot("3-live-clarity")?;

    // Pause and resume from the page: each asks first and lists the drones it affects.
    dash.click("#pause-resume")?;
    let items = dash.wait_for(
        "pausing asks for confirmation",
        10,
        "const m = document.getElementById('confirm');
         return m.hidden ? null : [...m.querySelectorAll('li')].map((li) => li.textContent)",
    )?;
    assert_eq!(items.as_array().map(Vec::len), Some(3), "{items}");
    dash.click("#confirm-ok")?;
    dash.wait_for(
        "the page shows the pause",
        10,
        "return document.getElementById('mission-status').textContent === 'paused'",
    )?;
    let paused: MissionView = admin.get(&format!("/api/missions/{id}"))?;
    assert_eq!(paused.status, MissionStatus::Paused);
    std::thread::sleep(Duration::from_millis(1_500));
    let still: MissionView = admin.get(&format!("/api/missions/{id}"))?;
    assert!(
        still.step <= paused.step + 1,
        "the clock went on while paused"
    );
    dash.click("#pause-resume")?;
    dash.wait_for(
        "resuming asks for confirmation",
        10,
        "return !document.getElementById('confirm').hidden",
    )?;
    dash.click("#confirm-ok")?;
    dash.wait_for(
        "the page shows it running",
        10,
        "return document.getElementById('mission-status').textContent === 'running'",
    )?;

    // Scrub back to the first moment: the map is that moment's again, not the live one.
    dash.wait_for(
        "more steps are drawn after the resume",
        60,
        &format!(
            "return clarity.debug().drawnStep >= {}",
            later.step.unwrap_or(s0) + 4
        ),
    )?;
    let live = dash.field()?;
    dash.eval(&format!(
        "const s = document.getElementById('scrub'); s.value = '{s0}';
         s.dispatchEvent(new Event('input', {{bubbles: true}})); return true"
    ))?;
    let shown = dash.wait_for(
        "the replayed step is drawn",
        20,
        &format!(
            "const d = clarity.debug();
             return d.mode === 'replay' && d.shown && d.shown.step === {s0} && d.replayStep === {s0} ? d : null"
        ),
    )?;
    let past = dash.field()?;
    let differs = live.changed(&past);
    let same = first.changed(&past);
    assert!(
        differs > 0.02,
        "replaying step {s0} looks like the live map ({:.1}% differ)",
        100.0 * differs
    );
    assert!(
        same < 0.005,
        "replaying step {s0} does not redraw it ({:.1}% differ); {shown}",
        100.0 * same
    );
    let badge = dash.eval("return document.getElementById('mode-badge').textContent")?;
    assert_eq!(badge, "REPLAY");
    dash.screenshot("4-replay")?;
    // Play the replay forward, then back to live.
    dash.click("#play")?;
    dash.wait_for(
        "the replay plays forward",
        20,
        &format!("const d = clarity.debug(); return d.replayStep > {s0} && d.shown && d.shown.step > {s0}"),
    )?;
    dash.click("#play")?;
    dash.click("#go-live")?;
    dash.wait_for(
        "the page is live again",
        10,
        "return clarity.debug().mode === 'live' && document.getElementById('mode-badge').textContent === 'LIVE'",
    )?;

    // Every layer draws, with its colour bar.
    for layer in ["wind", "sigma", "truth", "error", "clarity"] {
        dash.click(&format!("input[name=layer][value={layer}]"))?;
        let title = dash.wait_for(
            &format!("the {layer} layer is drawn"),
            20,
            &format!(
                "const d = clarity.debug();
                 return d.shown && d.shown.layer === '{layer}' ? document.getElementById('colorbar-title').textContent : null"
            ),
        )?;
        assert!(
            title.as_str().is_some_and(|t| t.contains('(')),
            "{layer}: no units in {title}"
        );
        if layer != "clarity" {
            dash.screenshot(&format!("5-layer-{layer}"))?;
        }
    }

    // A real mouse click on the map reads the point: clarity, estimate ± σ and truth.
    let at = dash.eval("return clarity.screenOf(1000, 2500)")?;
    let point = Point {
        x: at["x"].as_f64().unwrap_or(0.0),
        y: at["y"].as_f64().unwrap_or(0.0),
    };
    dash.tab.move_mouse_to_point(point)?;
    dash.tab.click_point(point)?;
    let readout = dash.wait_for(
        "the point readout",
        20,
        "const t = document.getElementById('point-panel').textContent;
         return t.includes('clarity') && t.includes('±') && /truth +u =/.test(t) ? t : null",
    )?;
    assert!(
        readout
            .as_str()
            .is_some_and(|t| t.contains("(1.00, 2.50) km")),
        "{readout}"
    );
    dash.wait_for(
        "the hover readout",
        10,
        "const e = document.getElementById('hover-readout'); return !e.hidden && e.textContent.includes('clarity')",
    )?;

    // A row of the fleet table highlights its drone.
    dash.click("#fleet-table tbody tr:nth-child(2)")?;
    dash.wait_for(
        "drone 1 is highlighted",
        10,
        "return clarity.debug().highlight === 1
           && document.querySelector('#fleet-table tbody tr:nth-child(2)').classList.contains('selected')",
    )?;
    dash.screenshot("6-highlight-and-point")?;

    // The downloads link the mission's recording and series.
    let links = dash.eval("return [document.getElementById('dl-rrd').getAttribute('href'), document.getElementById('dl-csv').getAttribute('href')]")?;
    assert_eq!(
        links,
        json!([
            format!("/api/missions/{id}/recording.rrd"),
            format!("/api/missions/{id}/series.csv")
        ])
    );

    // Stop the fleet from the page: the confirmation lists the processes.
    dash.click("#fleet-stop")?;
    let items = dash.wait_for(
        "stopping asks for confirmation",
        10,
        "const m = document.getElementById('confirm');
         return m.hidden ? null : [...m.querySelectorAll('li')].map((li) => li.textContent)",
    )?;
    let items: Vec<String> = serde_json::from_value(items)?;
    assert_eq!(items.len(), 3, "{items:?}");
    assert!(items.iter().all(|i| i.contains("pid")), "{items:?}");
    dash.click("#confirm-ok")?;
    dash.wait_for(
        "the fleet is stopped",
        30,
        "return document.getElementById('action-message').textContent.startsWith('Stopped')",
    )?;
    let fleet: FleetView = admin.get(&format!("/api/missions/{id}/fleet"))?;
    assert!(
        fleet
            .processes
            .iter()
            .all(|p| p.state == ProcessState::Exited),
        "{fleet:?}"
    );

    // No console errors but the one 422 the refused form caused.
    let errors = dash.unexpected_errors(|e| {
        e.source == "Network" && e.url.ends_with("/api/missions") && e.text.contains("422")
    });
    assert!(errors.is_empty(), "console errors: {errors:#?}");
    let refused = dash.errors.lock().map(|v| v.len()).unwrap_or(0);
    assert!(refused <= 1, "more than the one expected refusal logged");
    eprintln!("dashboard screenshots: {}/flow-*.png", dash.dir.display());
    Ok(())
}

/// Ten drones flown by this test through the agents' API, one step at a time: each posts its
/// committed plan, a reading and its telemetry (position, velocity, battery, nominal plan, T_S) at
/// every step, and the admin posts the truth (an analytic wind). The page sees exactly what a fleet
/// of agent processes shows it, at a rate the dev-profile agent processes cannot sustain on two
/// cores (they fall more than the 16 kept steps behind at 6 steps/s).
struct ScriptedFleet {
    stop: Arc<std::sync::atomic::AtomicBool>,
    driver: Option<std::thread::JoinHandle<anyhow::Result<u64>>>,
}

impl ScriptedFleet {
    fn start(
        url: &str,
        admin_token: &str,
        id: u64,
        drones: u32,
        grid: GridInfo,
    ) -> anyhow::Result<Self> {
        let http = reqwest::blocking::Client::builder()
            .timeout(Duration::from_secs(30))
            .build()?;
        let base = format!("{url}/api/missions/{id}");
        let admin_token = admin_token.to_string();
        let mut tokens = Vec::new();
        for _ in 0..drones {
            let c: AgentCredentials = http
                .post(format!("{base}/agents"))
                .bearer_auth(&admin_token)
                .json(&json!({}))
                .send()?
                .error_for_status()?
                .json()?;
            tokens.push(c.token);
        }
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let driver = std::thread::spawn(move || -> anyhow::Result<u64> {
            let post =
                |path: &str, token: &str, body: &Value| -> anyhow::Result<reqwest::StatusCode> {
                    let r = http
                        .post(format!("{base}{path}"))
                        .bearer_auth(token)
                        .json(body)
                        .send()?;
                    Ok(r.status())
                };
            // Drone i circles a centre of its own (5 × 2 of them, 800 m × 1500 m apart) at 15 m/s.
            let centre = |i: u32| {
                [
                    400.0 + 800.0 * f64::from(i % 5),
                    750.0 + 1500.0 * f64::from(i / 5),
                ]
            };
            let radius = 300.0;
            let omega = 15.0 / radius;
            let at = |i: u32, t: f64| {
                let c = centre(i);
                let a = omega * t + f64::from(i);
                [c[0] + radius * a.cos(), c[1] + radius * a.sin()]
            };
            let wind = |p: [f64; 2], t: f64| {
                let tau = std::f64::consts::TAU;
                [
                    4.0 * (tau * p[0] / 4000.0 + t / 900.0).sin(),
                    3.0 * (tau * p[1] / 3000.0 - t / 1200.0).cos(),
                ]
            };
            let dt = 5.0;
            let mut done = 0u64;
            let mut last: Option<u64> = None;
            while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                let view: MissionView = http.get(&base).send()?.json()?;
                if view.status == MissionStatus::Finished {
                    break;
                }
                let k = view.step;
                if last.is_some_and(|l| l >= k) {
                    std::thread::sleep(Duration::from_millis(5));
                    continue;
                }
                last = Some(k);
                let t = k as f64 * dt;
                let cells = (0..grid.ny).flat_map(|j| {
                    (0..grid.nx).map(move |i| {
                        [
                            grid.x0_m + (i as f64 + 0.5) * grid.dx_m,
                            grid.y0_m + (j as f64 + 0.5) * grid.dy_m,
                        ]
                    })
                });
                let truth: Vec<[f64; 2]> = cells.map(|p| wind(p, t)).collect();
                let components: Vec<Vec<f64>> = (0..2)
                    .map(|c| truth.iter().map(|w| w[c]).collect())
                    .collect();
                let r = http
                    .put(format!("{base}/truth"))
                    .bearer_auth(&admin_token)
                    .json(&json!({"step": k, "components": components}))
                    .send()?;
                anyhow::ensure!(
                    r.status().is_success() || r.status().as_u16() == 410,
                    "truth: {}",
                    r.status()
                );
                for (i, token) in (0u32..).zip(&tokens) {
                    let plan: Vec<[f64; 2]> =
                        (0..8).map(|j| at(i, t + f64::from(j) * dt)).collect();
                    let nominal: Vec<[f64; 2]> =
                        (0..12).map(|j| at(i, t + f64::from(j) * dt)).collect();
                    let end = plan[plan.len() - 1];
                    let proposal = json!({"step": k, "plan": {
                        "track": {"t0": t, "dt": dt, "positions": plan, "rest": {"center": end, "radius": 0.0}},
                        "tube_radius": 5.0,
                    }});
                    // Late or refused proposals only mean the drone keeps its previous plan.
                    let _ = post(&format!("/agents/{i}/proposals"), token, &proposal)?;
                    let t1 = t + dt;
                    let p = at(i, t1);
                    let reading = json!({"agent": i, "step": k + 1, "readings": [
                        {"sequence": k + 1, "time": t1, "position": p, "values": wind(p, t1)}
                    ]});
                    let _ = post("/measurements", token, &reading)?;
                    let a = omega * t1 + f64::from(i);
                    let telemetry = json!({
                        "time_s": t1, "position": p,
                        "velocity": [-15.0 * a.sin(), 15.0 * a.cos()],
                        "battery": (1.0 - t1 / 20_000.0).max(0.0),
                        "nominal": nominal, "controller": "scripted",
                        "commits": k + 1, "holds": 0, "switch_time_s": t + 6.0 * dt,
                    });
                    let _ = post(&format!("/agents/{i}/heartbeat"), token, &telemetry)?;
                }
                done += 1;
            }
            Ok(done)
        });
        Ok(Self {
            stop,
            driver: Some(driver),
        })
    }

    /// Stops the drones; the number of steps they flew.
    fn stop(&mut self) -> anyhow::Result<u64> {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        match self.driver.take() {
            Some(h) => h
                .join()
                .map_err(|_| anyhow::anyhow!("the scripted fleet panicked"))?,
            None => Ok(0),
        }
    }
}

impl Drop for ScriptedFleet {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

/// A 40 × 40 grid (a 4 × 3 km thesis mission at 100 × 75 m) with 10 drones under an accelerated
/// clock of 6 steps per wall second, watched for `run` after a warm-up.
fn page_keeps_up(run: Duration, name: &str) -> anyhow::Result<()> {
    let _one = BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let server = start_server()?;
    let admin = server.admin()?;
    let mut scenario = small_scenario(7_200.0, false)?;
    scenario.cell = [100.0, 75.0];
    let factor = 30.0;
    let mission = admin.create_mission(&scenario, 3, 50.0, ClockSpec::Accelerated { factor })?;
    let id = mission.id;
    let map: MapView = admin.get(&format!("/api/missions/{id}/maps/clarity"))?;
    let dims = [map.grid.nx, map.grid.ny];
    assert_eq!(dims, [40, 40]);
    let mut fleet = ScriptedFleet::start(&server.url, &server.admin_token, id, 10, map.grid)?;

    let dash = Dashboard::open(&format!("{}/?mission={id}", server.url), name)?;
    dash.tab
        .call_method(Performance::Enable { time_domain: None })?;
    dash.wait_for(
        "10 drones fly",
        90,
        "const s = clarity.state; return s.agents.length === 10 && s.agents.filter((a) => a.telemetry).length === 10 && clarity.debug().shown",
    )?;
    std::thread::sleep(Duration::from_secs(10));
    let m0 = dash.metrics(true)?;
    let d0 = dash.debug()?;
    let t0 = Instant::now();
    let mut lags = Vec::new();
    let mut heap_peak = 0.0f64;
    // The heap after a collection, every 10 s: a leak shows as a steady rise, noise does not.
    let mut heap_series = vec![(0.0, m0.get("JSHeapUsedSize").copied().unwrap_or(0.0) / 1e6)];
    let mut next_gc = 10;
    while t0.elapsed() < run {
        std::thread::sleep(Duration::from_secs(1));
        let d = dash.debug()?;
        lags.push(d["latestStep"].as_i64().unwrap_or(0) - d["drawnStep"].as_i64().unwrap_or(0));
        let elapsed = t0.elapsed().as_secs();
        let gc = elapsed >= next_gc && t0.elapsed() + Duration::from_secs(5) < run;
        let heap = dash
            .metrics(gc)?
            .get("JSHeapUsedSize")
            .copied()
            .unwrap_or(0.0)
            / 1e6;
        heap_peak = heap_peak.max(heap);
        if gc {
            heap_series.push((t0.elapsed().as_secs_f64(), heap));
            next_gc += 10;
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    let d1 = dash.debug()?;
    let m1 = dash.metrics(true)?;
    heap_series.push((wall, m1.get("JSHeapUsedSize").copied().unwrap_or(0.0) / 1e6));
    let max_lag = lags.iter().copied().max().unwrap_or(0);
    let mean_lag = lags.iter().sum::<i64>() as f64 / lags.len().max(1) as f64;
    // The growth over the second half of the run, after the page's buffers have filled.
    let half = heap_series
        .iter()
        .find(|(t, _)| *t >= wall / 2.0)
        .map_or(0.0, |(_, h)| *h);
    let flown = fleet.stop()?;
    dash.screenshot("40x40-10-drones")?;
    let rate = |k: &str| (d1[k].as_f64().unwrap_or(0.0) - d0[k].as_f64().unwrap_or(0.0)) / wall;
    let mb = |m: &std::collections::HashMap<String, f64>| {
        m.get("JSHeapUsedSize").copied().unwrap_or(0.0) / 1e6
    };
    let get =
        |m: &std::collections::HashMap<String, f64>, k: &str| m.get(k).copied().unwrap_or(f64::NAN);
    let server_rate = rate("latestStep");
    let events_rate = rate("events");
    let draws_rate = rate("fieldDraws");
    let (heap0, heap1) = (mb(&m0), mb(&m1));
    let (nodes0, nodes1) = (get(&m0, "Nodes"), get(&m1, "Nodes"));
    let lagged = d1["lagged"].as_i64().unwrap_or(0);
    let figures = json!({
        "wall_s": wall,
        "grid": dims,
        "drones": 10,
        "steps_flown_by_the_drones": flown,
        "server_steps_per_s": server_rate,
        "page_events_per_s": events_rate,
        "page_field_draws_per_s": draws_rate,
        "page_maps_fetched_per_s": rate("mapsFetched"),
        "page_map_draw_ms_per_s": rate("mapMs"),
        "max_lag_steps": max_lag,
        "lagged_events": lagged,
        "replay_by_step_param": d1["serverSteps"],
        "heap_start_mb": heap0,
        "heap_end_mb": heap1,
        "heap_peak_mb": heap_peak,
        "heap_after_gc_mb": heap_series.iter().map(|(t, h)| json!([t.round(), (h * 1000.0).round() / 1000.0])).collect::<Vec<_>>(),
        "mean_lag_steps": mean_lag,
        "dom_nodes_start": nodes0,
        "dom_nodes_end": nodes1,
        "listeners_start": get(&m0, "JSEventListeners"),
        "listeners_end": get(&m1, "JSEventListeners"),
    });
    let text = serde_json::to_string_pretty(&figures)?;
    std::fs::write(dash.dir.join(format!("{name}.json")), format!("{text}\n"))?;
    eprintln!("{name}: {text}");
    let errors = dash.unexpected_errors(|_| false);
    assert!(errors.is_empty(), "console errors: {errors:#?}");
    assert!(
        server_rate >= 5.0,
        "the server made only {server_rate:.1} steps/s: the check needs ≥ 5"
    );
    assert!(
        draws_rate >= 5.0 && events_rate >= 0.95 * server_rate,
        "the page fell behind: {text}"
    );
    assert!(
        max_lag <= 12 && mean_lag <= 3.0,
        "the map lagged behind: {text}"
    );
    assert_eq!(lagged, 0, "the event stream dropped events for the page");
    assert!(
        heap1 <= heap0 + 2.0 && heap1 <= half + 1.0,
        "the page's heap grew from {heap0:.2} MB ({half:.2} MB half-way) to {heap1:.2} MB"
    );
    assert!(nodes1 <= nodes0 + 50.0, "DOM nodes grew: {text}");
    Ok(())
}

/// The short run of the performance check, part of the normal suite.
#[test]
fn the_page_keeps_up_with_40x40_cells_and_10_drones_briefly() -> anyhow::Result<()> {
    page_keeps_up(Duration::from_secs(20), "perf-20s")
}

/// The 2-minute run (`cargo test -p clarity-tests --test dashboard -- --ignored`).
#[test]
#[ignore = "2 minutes; run with --ignored"]
fn the_page_keeps_up_with_40x40_cells_and_10_drones_for_2_minutes() -> anyhow::Result<()> {
    page_keeps_up(Duration::from_secs(120), "perf-120s")
}
