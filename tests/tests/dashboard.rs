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
    ClockSpec, FleetSeriesStep, GridInfo, MeasurementBatch, MissionStatus, ProcessState, Proposal,
    ReadingIn, TruthUpload,
};
use clarity_server::model::estimator::Assimilation;
use clarity_sim::client::{Client, MapKind, Method, StatusCode};
use clarity_tests::{register_agent, small_scenario, start_server};
use headless_chrome::browser::tab::point::Point;
use headless_chrome::protocol::cdp::types::Event;
use headless_chrome::protocol::cdp::{
    Emulation, HeapProfiler, Input, Log, Page, Performance, Runtime,
};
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

    /// Presses `key` (a key name of headless_chrome's US layout: "ArrowLeft", " ", "l", "Escape")
    /// at whatever has the focus, as a person would (keydown and keyup, trusted).
    fn press(&self, key: &str) -> anyhow::Result<()> {
        self.tab.press_key(key)?;
        Ok(())
    }

    /// A mouse event of the left button at (x, y) page px: pressed, moved with it held, released.
    fn mouse(
        &self,
        what: Input::DispatchMouseEventTypeOption,
        x: f64,
        y: f64,
    ) -> anyhow::Result<()> {
        let held = !matches!(what, Input::DispatchMouseEventTypeOption::MouseReleased);
        self.tab.call_method(Input::DispatchMouseEvent {
            Type: what,
            x,
            y,
            button: Some(Input::MouseButton::Left),
            click_count: Some(1),
            modifiers: None,
            timestamp: None,
            buttons: Some(u32::from(held)),
            force: None,
            tangential_pressure: None,
            tilt_x: None,
            tilt_y: None,
            twist: None,
            delta_x: None,
            delta_y: None,
            pointer_Type: None,
        })?;
        Ok(())
    }

    /// A real drag with the left button from (x, y) by (dx, dy) px, in `moves` equal moves.
    fn drag(&self, [x, y]: [f64; 2], [dx, dy]: [f64; 2], moves: u32) -> anyhow::Result<()> {
        use Input::DispatchMouseEventTypeOption::{MouseMoved, MousePressed, MouseReleased};
        self.mouse(MouseMoved, x, y)?;
        self.mouse(MousePressed, x, y)?;
        for k in 1..=moves {
            let f = f64::from(k) / f64::from(moves);
            self.mouse(MouseMoved, x + f * dx, y + f * dy)?;
        }
        self.mouse(MouseReleased, x + dx, y + dy)
    }

    /// Lays the page out as a window of `width` × `height` CSS px (`mobile`: a phone's viewport).
    fn viewport(&self, width: u32, height: u32, mobile: bool) -> anyhow::Result<()> {
        self.tab.call_method(Emulation::SetDeviceMetricsOverride {
            width,
            height,
            device_scale_factor: 1.0,
            mobile,
            scale: None,
            screen_width: None,
            screen_height: None,
            position_x: None,
            position_y: None,
            dont_set_visible_size: None,
            screen_orientation: None,
            viewport: None,
            display_feature: None,
            device_posture: None,
        })?;
        Ok(())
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

/// The whole dashboard flow, set up, fly and replay, on a small thesis mission under an accelerated clock.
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
        // In tiles of 8 × 8 nodes (the default halo of 1.61 km).
        ("f-tiles", "8".into()),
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
    let list = admin.missions()?;
    assert!(list.is_empty(), "a refused mission was created");

    // The scenario's zone instead.
    let clarity_server::api::NoFlyZone::Circle { center, radius_m } = &scenario.zones[0] else {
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
    let list = admin.missions()?;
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
    let list = admin.missions()?;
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
    let tiles = dash.wait_for(
        "the mission panel shows the tiles",
        10,
        "const e = document.getElementById('mission-tiles'); return e ? e.textContent : null",
    )?;
    assert_eq!(tiles, "tiles 8 × 8 nodes, halo 1.61 km");
    let view = admin.mission(id)?;
    let t = view.spec.tiles.expect("the form sent tiles");
    assert_eq!((t.nodes_x, t.nodes_y, t.halo_m), (8, 8, 1610.0));
    assert!(view.feasibility.warnings.is_empty(), "{view:?}");
    assert_eq!(view.spec.assimilation, Assimilation::White);
    assert_eq!(view.steps_refused, 0);
    let spec = &view.spec;
    let expected = scenario.mission_spec(7, 50.0, ClockSpec::Accelerated { factor });
    let corners =
        |d: &clarity_server::model::grid::DomainSpec| [d.x0_m, d.y0_m, d.width_m, d.height_m];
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
    let paused = admin.mission(id)?;
    assert_eq!(paused.status, MissionStatus::Paused);
    std::thread::sleep(Duration::from_millis(1_500));
    let still = admin.mission(id)?;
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
    let fleet = admin.fleet(id)?;
    assert!(
        fleet
            .processes
            .iter()
            .all(|p| p.state == ProcessState::Exited),
        "{fleet:?}"
    );
    // The table says so at once, not "active" until the server marks them lost for their silence.
    dash.wait_for(
        "the table shows the stopped drones",
        5,
        "const rows = [...document.querySelectorAll('#fleet-table tbody tr')];
         return rows.length === 3 && rows.every((r) => ['stopped', 'lost'].includes(r.querySelector('.c-state').textContent)
           && r.querySelector('.c-link').textContent === 'exited')",
    )?;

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

/// How a [`ScriptedFleet`] flies.
#[derive(Debug, Clone, Copy)]
struct Script {
    drones: u32,
    /// The battery drains linearly from full to empty over this many mission seconds.
    battery_life_s: f64,
    /// Drone `.0` falls silent (no proposal, reading or heartbeat) from step `.1` on.
    silent: Option<(u32, u64)>,
}

/// The map's size on screen: the canvases' box and the domain drawn in it (CSS px).
fn map_size(dash: &Dashboard) -> anyhow::Result<Value> {
    dash.eval(
        "const r = document.getElementById('map-stack').getBoundingClientRect();
         const s = clarity.state.spec.domain;
         const a = clarity.screenOf(s.x0_m || 0, s.y0_m || 0);
         const b = clarity.screenOf((s.x0_m || 0) + s.width_m, (s.y0_m || 0) + s.height_m);
         return {w: r.width, h: r.height, left: r.left, right: r.right,
                 domain_w: b.x - a.x, domain_h: a.y - b.y, page_w: document.documentElement.clientWidth}",
    )
}

/// Replay after a reload, states that stay true, what the user must see, the keyboard and the
/// narrow layouts, against four drones scripted through the agents' API on a short
/// mission under an accelerated clock of 6 steps per wall second: drone 3 falls silent at step 10
/// (the server marks it lost after 10 s, about step 70) and the mission ends at step 200.
#[test]
fn after_a_reload_replay_shows_every_drone_and_states_stay_true_in_chromium() -> anyhow::Result<()>
{
    let _one = BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let server = start_server()?;
    let admin = server.admin()?;
    let steps = 200u64;
    let scenario = small_scenario(5.0 * steps as f64, false)?;
    let mission =
        admin.create_mission(&scenario, 3, 50.0, ClockSpec::Accelerated { factor: 30.0 })?;
    let id = mission.id;
    let map = admin.map(id, MapKind::Clarity, None)?;
    let life = 5.0 * steps as f64;
    let script = Script {
        drones: 4,
        battery_life_s: life,
        silent: Some((3, 10)),
    };
    let _fleet = ScriptedFleet::start(&server.url, &server.admin_token, id, script, map.grid)?;
    let dash = Dashboard::open(&format!("{}/?mission={id}", server.url), "reload")?;
    dash.wait_for(
        "4 drones fly and 40 steps have passed",
        60,
        "const d = clarity.debug(); return d.agents === 4 && d.latestStep >= 40 && d.shown",
    )?;

    // Reload, and replay step 20 at once: its map (the server is asked at once whether it keeps
    // past steps) and every drone where the server's archive has it then.
    dash.tab.reload(false, None)?;
    dash.wait_for(
        "the reloaded page has its mission",
        30,
        &format!(
            "return !!window.clarity && clarity.debug().mission === {id} && clarity.debug().latestStep >= 40
               && clarity.debug().agents === 4"
        ),
    )?;
    // The battery chart has the batteries from before the reload (the server's fleet series):
    // every drone's at step 5, the script's (± 2 %), and no note that they start later.
    let early = 5u64;
    let before = dash.wait_for(
        "the battery chart has the batteries from before the reload",
        10,
        &format!(
            "const T = clarity.state.tracks;
             const b = [0, 1, 2, 3].map((a) => {{ const r = T.record(a, {early}); return r ? r.battery : null; }});
             return b.every((x) => x !== null) && document.getElementById('battery-note').textContent === '' ? b : null"
        ),
    )?;
    let expected = 1.0 - 5.0 * early as f64 / life;
    for b in before.as_array().into_iter().flatten() {
        let b = b.as_f64().unwrap_or(f64::NAN);
        assert!(
            (b - expected).abs() <= 0.02,
            "battery {b} at step {early} after the reload, expected about {expected:.3}"
        );
    }
    let k = 20u64;
    dash.eval(&format!(
        "const s = document.getElementById('scrub'); s.value = '{k}';
         s.dispatchEvent(new Event('input', {{bubbles: true}})); return true"
    ))?;
    // Well under the 10 s the page used to wait before asking.
    dash.wait_for(
        "the replayed step's map is drawn after the reload",
        6,
        &format!(
            "const d = clarity.debug();
             return d.mode === 'replay' && d.serverSteps && d.shown && d.shown.step === {k} && d.shown.mapStep === {k}"
        ),
    )?;
    let then = admin.trajectories(id, Some(k))?;
    let want: Vec<(u64, f64, f64)> = then
        .agents
        .iter()
        .filter_map(|a| {
            let p = a.position?;
            Some((u64::from(a.agent), p[0], p[1]))
        })
        .collect();
    assert_eq!(
        want.len(),
        4,
        "the archive has every drone at step {k}: {then:?}"
    );
    let markers = dash.wait_for(
        "every drone is drawn where the archive has it at the replayed step",
        10,
        &format!(
            "const want = {};
             const m = clarity.debug().markers;
             const ok = want.every(([i, x, y]) => m.some((q) => q.i === i && Math.abs(q.x - x) < 0.01 && Math.abs(q.y - y) < 0.01));
             return m.length === want.length && ok ? m : null",
            serde_json::to_string(&want)?
        ),
    )?;
    // Labels beside nearby markers never overlap.
    let overlap = dash.eval(
        "const l = clarity.debug().labels;
         for (let a = 0; a < l.length; a++) for (let b = a + 1; b < l.length; b++) {
           const p = l[a], q = l[b];
           if (p.x < q.x + q.w && q.x < p.x + p.w && p.y < q.y + q.h && q.y < p.y + p.h) return [p, q];
         }
         return null",
    )?;
    assert_eq!(overlap, Value::Null, "labels overlap; markers {markers}");
    // The table follows the replayed step.
    let when = dash.wait_for(
        "the fleet table says which step it shows",
        5,
        "const t = document.getElementById('fleet-when').textContent; return t.includes('step') ? t : null",
    )?;
    assert!(
        when.as_str()
            .is_some_and(|t| t.contains(&format!("step {k}"))),
        "{when}"
    );
    dash.screenshot("1-replay-after-reload")?;

    // A step this page received: the table shows that step's battery, not the latest one.
    let seen = dash
        .eval("return clarity.debug().latestStep")?
        .as_u64()
        .unwrap_or(0)
        + 3;
    dash.wait_for(
        "15 more steps pass",
        30,
        &format!("return clarity.debug().latestStep >= {}", seen + 15),
    )?;
    dash.eval(&format!(
        "const s = document.getElementById('scrub'); s.value = '{seen}';
         s.dispatchEvent(new Event('input', {{bubbles: true}})); return true"
    ))?;
    let shown = dash.wait_for(
        "the table shows the replayed step's batteries",
        10,
        &format!(
            "if (clarity.debug().replayStep !== {seen}) return null;
             // The rows are drawn with their label, on the next frame after the scrub.
             if (document.getElementById('fleet-when').textContent !== 'at step {seen} (replay)') return null;
             const t = [...document.querySelectorAll('#fleet-table tbody tr')].slice(0, 3).map((r) => r.querySelector('.c-batt').textContent);
             return t.every((x) => x.endsWith('%')) ? t.map((x) => parseFloat(x)) : null"
        ),
    )?;
    // What the server had of each drone at that step (its archive): the scripted fleet may
    // fall behind the 6 steps/s clock on loaded cores, so its formula is not the reference.
    let archived = admin.agent_series(id, Some(seen), Some(seen))?;
    let latest = admin.agent_series(id, Some(seen + 15), None)?;
    let battery_of = |steps: &[FleetSeriesStep], a: u32| {
        steps
            .first()
            .and_then(|s| s.agents.iter().find(|p| p.agent == a))
            .and_then(|p| p.battery)
            .map_or(f64::NAN, |b| 100.0 * b)
    };
    for (a, b) in (0u32..).zip(shown.as_array().into_iter().flatten()) {
        let b = b.as_f64().unwrap_or(f64::NAN);
        let then = battery_of(&archived, a);
        assert!(
            (b - then).abs() <= 0.5,
            "drone {a}: battery {b}% shown at step {seen}, the server had {then:.1}% then \
             ({:.1}% 15 steps later)",
            battery_of(&latest, a)
        );
    }
    let legend = dash.eval(
        "return [...document.querySelectorAll('#battery-legend .legend-item')].map((e) => e.textContent)",
    )?;
    assert_eq!(
        legend.as_array().map(Vec::len),
        Some(4),
        "the battery chart's legend: {legend}"
    );

    // Drone 3 is lost: an alert, and the table says so.
    let lost = dash.wait_for(
        "drone 3 is shown lost, with an alert",
        40,
        "if (clarity.debug().mode !== 'live') document.getElementById('go-live').click();
         const row = document.querySelector('#fleet-table tbody tr:nth-child(4)');
         const a = clarity.debug().alerts.find((t) => t.includes('#3') && t.includes('lost'));
         return row && row.querySelector('.c-state').textContent === 'lost'
           && row.querySelector('.c-link').textContent === 'lost' && a ? a : null",
    )?;
    eprintln!("alert: {lost}");

    // The keyboard: ← / → step, Space plays and pauses, L goes live; not while typing.
    dash.eval(&format!(
        "const s = document.getElementById('scrub'); s.value = '{seen}';
         s.dispatchEvent(new Event('input', {{bubbles: true}})); return true"
    ))?;
    dash.eval("document.activeElement.blur(); return true")?;
    dash.press("ArrowLeft")?;
    dash.wait_for(
        "← steps back",
        5,
        &format!("return clarity.debug().replayStep === {}", seen - 1),
    )?;
    dash.press("ArrowRight")?;
    dash.wait_for(
        "→ steps forward",
        5,
        &format!("return clarity.debug().replayStep === {seen}"),
    )?;
    dash.press(" ")?;
    dash.wait_for(
        "Space plays the replay",
        5,
        &format!("const d = clarity.debug(); return d.playing && d.replayStep > {seen}"),
    )?;
    dash.press(" ")?;
    dash.wait_for("Space pauses it", 5, "return !clarity.debug().playing")?;
    dash.press("l")?;
    dash.wait_for("L goes live", 5, "return clarity.debug().mode === 'live'")?;
    dash.press(" ")?;
    dash.wait_for(
        "Space freezes the live view",
        5,
        "const d = clarity.debug(); return d.mode === 'replay' && !d.playing",
    )?;
    dash.eval("document.getElementById('trail-length').focus(); return true")?;
    let before = dash.debug()?;
    dash.press("l")?;
    dash.press("ArrowLeft")?;
    std::thread::sleep(Duration::from_millis(300));
    let after = dash.debug()?;
    assert_eq!(
        (after["mode"].clone(), after["replayStep"].clone()),
        (before["mode"].clone(), before["replayStep"].clone()),
        "keys typed in a form field moved the timeline"
    );
    dash.eval("document.activeElement.blur(); return true")?;
    dash.press("l")?;
    dash.wait_for(
        "L goes live again",
        5,
        "return clarity.debug().mode === 'live'",
    )?;
    // Zoom, pan and follow: the + button and 0; a drag moves the view and pins no point; Follow
    // keeps drone 1 at the centre.
    dash.click("#zoom-in")?;
    dash.wait_for("+ zooms in", 5, "return clarity.debug().zoom === 1.5")?;
    let c0 = dash.debug()?["center"].clone();
    let mid = dash.eval("return clarity.screenOf(2000, 1500)")?;
    let (mx, my) = (
        mid["x"].as_f64().unwrap_or(0.0),
        mid["y"].as_f64().unwrap_or(0.0),
    );
    dash.drag([mx, my], [90.0, 90.0], 6)?;
    let panned = dash.wait_for(
        "a drag pans the map",
        5,
        "const c = clarity.debug().center; return c ? c : null",
    )?;
    let s = dash.eval("return clarity.state.pin")?;
    assert_eq!(s, Value::Null, "the drag pinned a point");
    assert_ne!(panned, c0, "the drag did not move the view");
    // 90 px right and down moves the centre left and up (north) by 90 px of the map's scale.
    let (px, py) = (
        panned[0].as_f64().unwrap_or(0.0),
        panned[1].as_f64().unwrap_or(0.0),
    );
    assert!(px < 2000.0 && py > 1500.0, "panned to {panned}");
    dash.press("0")?;
    dash.wait_for(
        "0 shows the whole domain",
        5,
        "const d = clarity.debug(); return d.zoom === 1 && d.center === null",
    )?;
    dash.set(&[("follow", "1".into())])?;
    dash.wait_for(
        "the map follows drone 1",
        10,
        "const d = clarity.debug();
         const m = d.markers.find((q) => q.i === 1);
         return d.following === 1 && d.zoom >= 2 && m && d.center
           && Math.hypot(d.center[0] - m.x, d.center[1] - m.y) < 1",
    )?;
    dash.screenshot("1b-follow")?;
    dash.click("#zoom-fit")?;
    dash.wait_for(
        "Fit stops following and shows the whole domain",
        5,
        "const d = clarity.debug(); return d.following === null && d.zoom === 1",
    )?;
    // A grid drawn whole is never asked for a window, however far zoomed in.
    let d = dash.debug()?;
    assert_eq!(d["windowFetches"], json!(0), "{d}");

    // The wind arrows have a key; σ's range can follow the data.
    dash.click("input[name=layer][value=wind]")?;
    let key = dash.wait_for(
        "the wind layer draws its arrows' key",
        10,
        "const d = clarity.debug(); return d.shown && d.shown.layer === 'wind' && d.arrowKey",
    )?;
    assert!(
        key["px"].as_f64().is_some_and(|p| p > 5.0)
            && key["value"].as_f64().is_some_and(|v| v > 0.0),
        "{key}"
    );
    dash.click("input[name=layer][value=sigma]")?;
    dash.set(&[("range", "data".into())])?;
    let title = dash.wait_for(
        "σ is drawn over the range of its data",
        10,
        "const d = clarity.debug(); const t = document.getElementById('colorbar-title').textContent;
         return d.shown && d.shown.layer === 'sigma' && t.includes('range of this map') ? t : null",
    )?;
    eprintln!("colour bar: {title}");
    dash.screenshot("1c-sigma-data-range")?;
    dash.set(&[("range", "fixed".into())])?;
    dash.click("input[name=layer][value=clarity]")?;

    // Esc closes the dialogs: the setup form, and a confirmation (which then launches nothing).
    dash.click("#new-mission")?;
    dash.wait_for(
        "the form opens",
        5,
        "return !document.getElementById('setup').hidden",
    )?;
    dash.press("Escape")?;
    dash.wait_for(
        "Esc closes the form",
        5,
        "return document.getElementById('setup').hidden",
    )?;
    dash.set(&[("token", server.admin_token.clone())])?;
    dash.eval("document.activeElement.blur(); return true")?;
    dash.click("#fleet-launch")?;
    dash.wait_for(
        "the launch asks for confirmation",
        5,
        "return !document.getElementById('confirm').hidden",
    )?;
    dash.press("Escape")?;
    dash.wait_for(
        "Esc closes the confirmation",
        5,
        "return document.getElementById('confirm').hidden",
    )?;
    let launched = admin.fleet(id)?;
    assert!(launched.processes.is_empty(), "Esc launched: {launched:?}");

    // Narrow windows keep a usable map: a tablet's 800 px and a phone's 390 px.
    for (w, h, mobile) in [(800, 900, false), (390, 844, true)] {
        dash.viewport(w, h, mobile)?;
        let size = dash.wait_for(
            &format!("the map is laid out at {w} px"),
            10,
            &format!(
                "if (window.innerWidth !== {w}) return null;
                 const d = clarity.debug(); return d.shown ? true : null"
            ),
        )?;
        std::thread::sleep(Duration::from_millis(300));
        let size = map_size(&dash).map(|s| json!([size, s]))?;
        let s = &size[1];
        eprintln!("map at {w} px: {s}");
        let f = |k: &str| s[k].as_f64().unwrap_or(0.0);
        assert!(
            f("w") >= 300.0 && f("h") >= 250.0 && f("domain_w") >= 280.0,
            "at {w} px the map is too small: {s}"
        );
        assert!(
            f("left") >= 0.0 && f("right") <= f64::from(w) + 0.5,
            "at {w} px the map does not fit the width: {s}"
        );
        dash.screenshot(&format!("2-narrow-{w}"))?;
    }
    dash.tab
        .call_method(Emulation::ClearDeviceMetricsOverride(None))?;

    // The mission finishes: shown at once, without a reload.
    let finished = dash.wait_for(
        "the finished mission is shown without a reload",
        60,
        "const states = [...document.querySelectorAll('#fleet-table .c-state')].map((e) => e.textContent);
         const d = clarity.debug();
         return document.getElementById('mission-status').textContent === 'finished'
           && states.length === 4 && states.every((s) => s === 'finished')
           && document.getElementById('fleet-launch').disabled
           && d.plansDrawn === 0
           && d.alerts.some((t) => t.includes('finished')) ? d.alerts : null",
    )?;
    let view = admin.mission(id)?;
    assert_eq!(view.status, MissionStatus::Finished, "{finished}");
    dash.screenshot("3-finished")?;
    // Alerts go with their × or with Esc.
    let n = finished.as_array().map_or(0, Vec::len);
    dash.click("#alerts .alert .alert-close")?;
    dash.wait_for(
        "× dismisses an alert",
        5,
        &format!("return clarity.debug().alerts.length === {}", n - 1),
    )?;
    dash.press("Escape")?;
    dash.wait_for(
        "Esc dismisses the alerts",
        5,
        "return clarity.debug().alerts.length === 0",
    )?;

    // The per-drone CSV the button links: the server's, a row per drone and archived step.
    let csv = dash.eval(
        "const a = document.getElementById('dl-drones');
         if (!a.getAttribute('href').endsWith('/agents/series.csv')) return a.getAttribute('href');
         return await (await fetch(a.href)).text()",
    )?;
    let csv = csv.as_str().unwrap_or_default();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some(
            "step,time_s,agent,x_m,y_m,battery,state,commits,holds,readings,readings_refused,readings_late"
        )
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    for a in 0..4 {
        let full = rows
            .iter()
            .filter(|r| {
                r.len() == 12
                    && r[2] == a.to_string()
                    && !r[3].is_empty()
                    && !r[5].is_empty()
                    && !r[7].is_empty()
            })
            .count();
        assert!(full >= 20, "drone {a}: {full} full rows in the CSV");
    }
    assert!(
        rows.iter()
            .all(|r| r.len() == 12 && !r[10].is_empty() && !r[11].is_empty()),
        "rows without their refused-readings counts"
    );

    let errors = dash.unexpected_errors(|_| false);
    assert!(errors.is_empty(), "console errors: {errors:#?}");
    Ok(())
}

/// A 30 × 30 km lockstep mission at 100 m on tiles (300 × 300 nodes, above the page's
/// OVERVIEW_CELLS): its id.
fn large_mission(admin: &Client) -> anyhow::Result<u64> {
    let mut spec = clarity_tests::small_mission_spec(
        "large",
        2,
        json!({"mode": "lockstep", "deadline_s": 30.0}),
        600.0,
    );
    spec["domain"] = json!({"x0_m": 0.0, "y0_m": 0.0, "width_m": 30000.0, "height_m": 30000.0});
    spec["grid"] = json!({"dx_m": 100.0, "dy_m": 100.0});
    // Small tiles and a one-cell halo: the test's memory stays near 100 MB.
    spec["tiles"] = json!({"nodes_x": 4, "nodes_y": 4, "halo_m": 100.0});
    Ok(clarity_tests::create_mission(admin, &spec)?.id)
}

/// A grid above the page's OVERVIEW_CELLS (pump.js) is fetched and drawn as a decimated overview:
/// 300 × 300 nodes on tiles (30 × 30 km at 100 m) as every second node, 150 × 150.
#[test]
fn a_large_grid_is_drawn_as_a_decimated_overview_in_chromium() -> anyhow::Result<()> {
    let _one = BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let server = start_server()?;
    let admin = server.admin()?;
    let id = large_mission(&admin)?;
    let dash = Dashboard::open(&format!("{}/?mission={id}", server.url), "overview")?;
    let drawn = dash.wait_for(
        "the overview is drawn",
        60,
        "const d = clarity.debug(); const g = clarity.state.grid;
         const e = document.getElementById('mission-grid');
         return d.shown && g && e ? {nx: g.nx, ny: g.ny, dx: g.dx_m, text: e.textContent} : null",
    )?;
    assert_eq!(
        drawn,
        json!({"nx": 150, "ny": 150, "dx": 200, "text": "grid 300 × 300, drawn 150 × 150"}),
    );
    // Every map request asked for the stride (none fetched the 90 000 nodes).
    let asked = dash.eval(
        "return performance.getEntriesByType('resource').map((e) => e.name).filter((u) => u.includes('/maps/'))",
    )?;
    let asked = asked.as_array().cloned().unwrap_or_default();
    assert!(!asked.is_empty(), "no map requests seen");
    for url in &asked {
        assert!(
            url.as_str().is_some_and(|u| u.contains("stride=2")),
            "{url}"
        );
    }
    dash.screenshot("overview")?;
    Ok(())
}

/// Waits until the page draws a window (web/js/window.js) of the shown step that covers the
/// visible part of the domain (nodes of 100 m from the origin) and `body` (given `d`, the page's
/// `clarity.debug()`) returns something; that.
fn drawn_window(dash: &Dashboard, what: &str, body: &str) -> anyhow::Result<Value> {
    dash.wait_for(
        what,
        15,
        &format!(
            "const d = clarity.debug(); const w = d.window, v = d.visible;
             if (!w || !w.drawn || !d.shown || !d.shown.window || w.step !== d.shown.step) return null;
             const covers = 100 * w.i0 <= v[0] + 1e-6 && 100 * (w.i0 + w.ni) >= v[1] - 1e-6
               && 100 * w.j0 <= v[2] + 1e-6 && 100 * (w.j0 + w.nj) >= v[3] - 1e-6;
             if (!covers) return null;
             {body}"
        ),
    )
}

/// Zoomed in on a large grid, the page fetches the part in view at full resolution and draws it
/// over the overview; zoomed out again it drops it.
#[test]
fn zooming_into_a_large_grid_draws_a_full_resolution_window_in_chromium() -> anyhow::Result<()> {
    let _one = BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let server = start_server()?;
    let admin = server.admin()?;
    let id = large_mission(&admin)?;
    // 900 readings (at most 1000 a step) 600 m apart over the middle 18 × 18 km close step 1:
    // most tiles (of 400 m) there hold one, so its maps differ from node to node.
    let agent = admin.with_token(&register_agent(&admin, id)?.token);
    agent.propose(
        id,
        0,
        &Proposal {
            step: 0,
            plan: None,
        },
    )?;
    let tau = std::f64::consts::TAU;
    let readings = (0..30u32)
        .flat_map(|b| (0..30u32).map(move |a| (a, b)))
        .zip(1u64..)
        .map(|((a, b), sequence)| {
            let p = [6137.0 + 600.0 * f64::from(a), 6263.0 + 600.0 * f64::from(b)];
            ReadingIn {
                agent: None,
                sequence,
                time: 5.0,
                position: p,
                values: vec![
                    4.0 * (tau * p[0] / 8000.0).sin(),
                    3.0 * (tau * p[1] / 6000.0).cos(),
                ],
            }
        })
        .collect();
    agent.post_measurements(
        id,
        &MeasurementBatch {
            agent: 0,
            step: Some(1),
            readings,
        },
    )?;
    let dash = Dashboard::open(&format!("{}/?mission={id}", server.url), "window")?;
    dash.wait_for(
        "step 1 is drawn as the overview",
        60,
        "const d = clarity.debug(); return d.shown && d.shown.step === 1 && d.serverSteps
           && document.getElementById('mission-grid') ? d : null",
    )?;
    let d = dash.debug()?;
    assert_eq!(
        (d["window"].clone(), d["windowFetches"].clone()),
        (Value::Null, json!(0)),
        "a window of the whole view: {d}"
    );

    // Keyboard + three times: ×3.375 about the centre, where every node can be drawn.
    for _ in 0..3 {
        dash.press("+")?;
    }
    dash.wait_for("+ zooms in", 5, "return clarity.debug().zoom === 3.375")?;
    let first = drawn_window(&dash, "the window is drawn", "return d")?;
    let w = &first["window"];
    assert_eq!(
        (
            w["stride"].clone(),
            w["layer"].clone(),
            w["nx"].clone(),
            w["ny"].clone()
        ),
        (json!(1), json!("clarity"), w["ni"].clone(), w["nj"].clone()),
        "{first}"
    );
    let cells = w["ni"].as_u64().unwrap_or(0) * w["nj"].as_u64().unwrap_or(0);
    assert!(cells > 0 && cells <= 256 * 256, "{first}");
    let text = format!(
        "grid 300 × 300, drawn 150 × 150, window {} × {} at full resolution",
        w["ni"], w["nj"]
    );
    dash.wait_for(
        "the mission panel says what is drawn",
        5,
        &format!(
            "return document.getElementById('mission-grid').textContent === {}",
            serde_json::to_string(&text)?
        ),
    )?;
    dash.screenshot("zoomed")?;

    // A real drag of 300 px to the left: the window follows the view once it settles (and a
    // window drawn during the drag, of a view gone by, is replaced).
    let mid = dash.eval(
        "const r = document.getElementById('map-overlay').getBoundingClientRect();
         return {x: r.left + r.width / 2, y: r.top + r.height / 2}",
    )?;
    let (mx, my) = (
        mid["x"].as_f64().unwrap_or(0.0),
        mid["y"].as_f64().unwrap_or(0.0),
    );
    dash.drag([mx, my], [-300.0, 0.0], 4)?;
    let panned = drawn_window(
        &dash,
        "the window follows a drag",
        &format!(
            "return d.window.i0 > {} && d.center && d.center[0] > 15000 ? d : null",
            w["i0"]
        ),
    )?;
    let w = &panned["window"];
    assert_eq!(w["stride"], json!(1), "{panned}");

    // The values the page holds (and draws) for the window are the server's at stride 1 there.
    let compare = "const w = clarity.state.window; const out = {};
         for (const [n, m] of Object.entries(w.maps)) {
           const [, route, c] = /^([a-z]+)(\\d*)$/.exec(n);
           // The parameters in another order than the page's: this request is the test's.
           const url = `/api/missions/${clarity.state.id}/maps/${route}?i0=${w.i0}&j0=${w.j0}&ni=${w.ni}&nj=${w.nj}`
             + `&format=f32&step=${m.step}${c ? `&component=${c}` : ''}`;
           const r = await fetch(url);
           const direct = new Float32Array(await r.arrayBuffer());
           let same = direct.length === m.values.length, pairs = 0;
           for (let k = 0; same && k < direct.length; k++) same = Object.is(direct[k], m.values[k]);
           // A magnified overview repeats each value along a row: here neighbours differ.
           for (let k = 0; k + 1 < direct.length; k += 2) if (direct[k] !== direct[k + 1]) pairs++;
           out[n] = {same, nodes: direct.length, pairs, nx: Number(r.headers.get('x-grid-nx')),
             dx: Number(r.headers.get('x-grid-dx')), held: [w.grid.nx, w.grid.dx_m]};
         }
         return out";
    let check = |layer: &str, names: &[&str], w: &Value| -> anyhow::Result<()> {
        let got = dash.eval(compare)?;
        let nodes = w["ni"].as_u64().unwrap_or(0) * w["nj"].as_u64().unwrap_or(0);
        for n in names {
            let m = &got[*n];
            assert_eq!(m["same"], json!(true), "{layer}: {n}: {got}");
            assert_eq!(m["nodes"], json!(nodes), "{layer}: {n}: {got}");
            assert_eq!(
                (m["nx"].clone(), m["dx"].clone()),
                (w["ni"].clone(), json!(100)),
                "{got}"
            );
            assert_eq!(m["held"], json!([w["ni"], 100]), "{layer}: {n}: {got}");
            let pairs = m["pairs"].as_u64().unwrap_or(0);
            assert!(
                pairs * 10 > nodes,
                "{layer}: {n}: too uniform to tell: {got}"
            );
        }
        Ok(())
    };
    check("clarity", &["clarity"], w)?;
    // Drawn where it belongs: on screen, the centre of each of 49 nodes across the view has that
    // node's colour (viridis over 0..1).
    let misplaced = dash.eval(
        "const { lut } = await import('/js/colors.js');
         const table = lut('viridis');
         const w = clarity.state.window, g = w.grid, [vx0, vx1, vy0, vy1] = clarity.debug().visible;
         const c = document.getElementById('map-field'), r = c.getBoundingClientRect();
         const dpr = c.width / r.width, ctx = c.getContext('2d');
         const bad = [];
         for (let a = 1; a < 8; a++) for (let b = 1; b < 8; b++) {
           const i = Math.floor((vx0 + (vx1 - vx0) * a / 8 - g.x0_m) / g.dx_m);
           const j = Math.floor((vy0 + (vy1 - vy0) * b / 8 - g.y0_m) / g.dy_m);
           const p = clarity.screenOf(g.x0_m + (i + 0.5) * g.dx_m, g.y0_m + (j + 0.5) * g.dy_m);
           const px = ctx.getImageData(Math.floor((p.x - r.left) * dpr), Math.floor((p.y - r.top) * dpr), 1, 1).data;
           const k = 4 * Math.max(0, Math.min(255, Math.round(w.maps.clarity.values[j * g.nx + i] * 255)));
           if ([0, 1, 2].some((q) => Math.abs(px[q] - table[k + q]) > 1)) bad.push({i, j, drawn: [...px], want: [...table.slice(k, k + 3)]});
         }
         return bad",
    )?;
    assert_eq!(misplaced, json!([]), "nodes drawn in the wrong colour");

    // A layer change refetches the window for what is shown.
    dash.click("input[name=layer][value=wind]")?;
    let wind = drawn_window(
        &dash,
        "the wind layer's window is drawn",
        "return d.window.layer === 'wind' && d.shown.layer === 'wind' ? d : null",
    )?;
    assert_eq!(wind["window"]["stride"], json!(1), "{wind}");
    check("wind", &["mean0", "mean1"], &wind["window"])?;

    // A replayed step refetches the window for it; going live again, for the latest.
    dash.press("ArrowLeft")?;
    drawn_window(
        &dash,
        "the replayed step's window is drawn",
        "return d.mode === 'replay' && d.window.step === 0 && d.window.stride === 1 ? d : null",
    )?;
    dash.press("l")?;
    drawn_window(
        &dash,
        "the live window is drawn again",
        "return d.mode === 'live' && d.window.step === 1 && d.window.layer === 'wind' ? d : null",
    )?;

    // Every window request asked for a window at stride 1, every other map request for the
    // overview's stride.
    let asked = dash.eval(
        "return performance.getEntriesByType('resource').map((e) => e.name)
           .filter((u) => u.includes('/maps/') && !u.includes('?i0='))",
    )?;
    let asked: Vec<String> = asked
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|u| u.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default();
    let windows: Vec<&String> = asked.iter().filter(|u| u.contains("i0=")).collect();
    assert!(windows.len() >= 4, "{asked:#?}");
    for u in &asked {
        let window = ["&i0=", "&j0=", "&ni=", "&nj="]
            .iter()
            .all(|p| u.contains(p))
            && u.ends_with("&stride=1");
        let overview = u.ends_with("&stride=2") && !u.contains("i0=");
        assert!(window || overview, "{u}");
    }

    // Zoomed out again the overview suffices: the window goes, and nothing more is asked.
    dash.press("0")?;
    dash.wait_for(
        "0 drops the window",
        5,
        "const d = clarity.debug();
         return d.zoom === 1 && d.window === null && d.shown && d.shown.window === null
           && document.getElementById('mission-grid').textContent === 'grid 300 × 300, drawn 150 × 150'",
    )?;
    let fetched = dash.debug()?["windowFetches"].clone();
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(dash.debug()?["windowFetches"], fetched);
    let errors = dash.unexpected_errors(|_| false);
    assert!(errors.is_empty(), "console errors: {errors:#?}");
    Ok(())
}

/// Labels of drones close together are placed apart: none overlaps another or covers a marker
/// (`placeLabels` of web/js/map.js, run in the page).
#[test]
fn labels_of_drones_close_together_do_not_overlap_in_chromium() -> anyhow::Result<()> {
    let _one = BROWSER.lock().unwrap_or_else(|e| e.into_inner());
    let server = start_server()?;
    let dash = Dashboard::open(&format!("{}/", server.url), "labels")?;
    let bad = dash.eval(
        "const { placeLabels } = await import('/js/map.js');
         const overlap = (a, b) => a.x < b.x + b.w && b.x < a.x + a.w && a.y < b.y + b.h && b.y < a.y + a.h;
         const cases = [
           Array.from({length: 10}, (_, i) => ({x: 200 + 3 * i, y: 200 + 2 * (i % 3), r: 6})),
           Array.from({length: 16}, (_, i) => ({x: 100 + 14 * (i % 4), y: 100 + 14 * Math.floor(i / 4), r: 6})),
           [{x: 50, y: 50, r: 6}, {x: 58, y: 50, r: 6}],
         ];
         for (const markers of cases) {
           const sizes = markers.map((_, i) => ({w: i < 10 ? 8 : 14, h: 11}));
           const boxes = placeLabels(markers, sizes);
           for (let a = 0; a < boxes.length; a++) {
             for (let b = a + 1; b < boxes.length; b++) if (overlap(boxes[a], boxes[b])) return {labels: [a, b], markers};
             for (const m of markers) if (overlap(boxes[a], {x: m.x - m.r, y: m.y - m.r, w: 2 * m.r, h: 2 * m.r})) return {label: a, marker: m};
           }
         }
         return null",
    )?;
    assert_eq!(bad, Value::Null);
    Ok(())
}

/// Drones flown by this test through the agents' API, one step at a time: each posts its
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
        script: Script,
        grid: GridInfo,
    ) -> anyhow::Result<Self> {
        let Script {
            drones,
            battery_life_s,
            silent,
        } = script;
        let admin = Client::builder(url)
            .timeout(Duration::from_secs(30))
            .token(admin_token)
            .build()?;
        let base = format!("/api/missions/{id}");
        let mut agents = Vec::new();
        for _ in 0..drones {
            agents.push(admin.with_token(&register_agent(&admin, id)?.token));
        }
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let driver = std::thread::spawn(move || -> anyhow::Result<u64> {
            // Any answer will do (a late or refused proposal keeps the previous plan): the status.
            let post = |path: &str, agent: &Client, body: &Value| -> anyhow::Result<StatusCode> {
                Ok(agent
                    .send_json(Method::POST, &format!("{base}{path}"), Some(body))?
                    .status)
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
                let view = admin.mission(id)?;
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
                match admin.put_truth(
                    id,
                    &TruthUpload {
                        step: k,
                        components,
                    },
                ) {
                    Ok(()) => {}
                    Err(e) if e.status() == Some(StatusCode::GONE) => {}
                    Err(e) => anyhow::bail!("truth: {e}"),
                }
                for (i, agent) in (0u32..).zip(&agents) {
                    if silent.is_some_and(|(d, from)| d == i && k >= from) {
                        continue;
                    }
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
                    let _ = post(&format!("/agents/{i}/proposals"), agent, &proposal)?;
                    let t1 = t + dt;
                    let p = at(i, t1);
                    let reading = json!({"agent": i, "step": k + 1, "readings": [
                        {"sequence": k + 1, "time": t1, "position": p, "values": wind(p, t1)}
                    ]});
                    let _ = post("/measurements", agent, &reading)?;
                    let a = omega * t1 + f64::from(i);
                    let telemetry = json!({
                        "time_s": t1, "position": p,
                        "velocity": [-15.0 * a.sin(), 15.0 * a.cos()],
                        "battery": (1.0 - t1 / battery_life_s).max(0.0),
                        "nominal": nominal, "controller": "scripted",
                        "commits": k + 1, "holds": 0, "switch_time_s": t + 6.0 * dt,
                    });
                    let _ = post(&format!("/agents/{i}/heartbeat"), agent, &telemetry)?;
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
    let map = admin.map(id, MapKind::Clarity, None)?;
    let dims = [map.grid.nx, map.grid.ny];
    assert_eq!(dims, [40, 40]);
    let script = Script {
        drones: 10,
        battery_life_s: 20_000.0,
        silent: None,
    };
    let mut fleet = ScriptedFleet::start(&server.url, &server.admin_token, id, script, map.grid)?;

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
    // The heap in MB; Chromium always reports it, so a missing metric is an error, not 0 MB.
    let mb = |m: &std::collections::HashMap<String, f64>| -> anyhow::Result<f64> {
        match m.get("JSHeapUsedSize") {
            Some(bytes) => Ok(bytes / 1e6),
            None => anyhow::bail!(
                "Performance.getMetrics reported no JSHeapUsedSize (metrics: {:?}): the heap check cannot run",
                m.keys().collect::<Vec<_>>()
            ),
        }
    };
    let mut heap_series = vec![(0.0, mb(&m0)?)];
    let mut next_gc = 10;
    while t0.elapsed() < run {
        std::thread::sleep(Duration::from_secs(1));
        let d = dash.debug()?;
        lags.push(d["latestStep"].as_i64().unwrap_or(0) - d["drawnStep"].as_i64().unwrap_or(0));
        let elapsed = t0.elapsed().as_secs();
        let gc = elapsed >= next_gc && t0.elapsed() + Duration::from_secs(5) < run;
        let heap = mb(&dash.metrics(gc)?)?;
        heap_peak = heap_peak.max(heap);
        if gc {
            heap_series.push((t0.elapsed().as_secs_f64(), heap));
            next_gc += 10;
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    let d1 = dash.debug()?;
    // The server's latest step now: the page must reach it, however fast this machine steps.
    let server_step = admin.mission(id)?.step;
    let caught_up = dash.wait_for(
        "the page reaches the server's latest step",
        30,
        &format!("const d = clarity.debug(); return d.latestStep >= {server_step} ? d : null"),
    );
    let m1 = dash.metrics(true)?;
    heap_series.push((wall, mb(&m1)?));
    let max_lag = lags.iter().copied().max().unwrap_or(0);
    let mean_lag = lags.iter().sum::<i64>() as f64 / lags.len().max(1) as f64;
    // The growth over the second half of the run, after the page's buffers have filled.
    let half = heap_series
        .iter()
        .find(|(t, _)| *t >= wall / 2.0)
        .map_or(0.0, |(_, h)| *h);
    let flown = fleet.stop()?;
    dash.screenshot("40x40-10-drones")?;
    let delta = |k: &str| d1[k].as_i64().unwrap_or(0) - d0[k].as_i64().unwrap_or(0);
    let rate = |k: &str| (d1[k].as_f64().unwrap_or(0.0) - d0[k].as_f64().unwrap_or(0.0)) / wall;
    let get =
        |m: &std::collections::HashMap<String, f64>, k: &str| m.get(k).copied().unwrap_or(f64::NAN);
    let server_rate = rate("latestStep");
    let events_rate = rate("events");
    let draws_rate = rate("fieldDraws");
    let (heap0, heap1) = (mb(&m0)?, mb(&m1)?);
    let (nodes0, nodes1) = (get(&m0, "Nodes"), get(&m1, "Nodes"));
    let lagged = d1["lagged"].as_i64().unwrap_or(0);
    let figures = json!({
        "wall_s": wall,
        "grid": dims,
        "drones": 10,
        "steps_flown_by_the_drones": flown,
        "server_steps_per_s": server_rate,
        "server_step_at_end": server_step,
        "page_steps_seen": delta("latestStep"),
        "page_step_events": delta("events"),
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
    // Counted in steps, not per wall second, so a slow machine (which steps slower) passes and a
    // page that misses steps fails: the page had a step event for every step it advanced over
    // (none skipped), the field was redrawn, and the page then reached the server's latest step.
    let (steps_seen, step_events) = (delta("latestStep"), delta("events"));
    assert!(
        steps_seen > 0,
        "the page saw no step in {wall:.0} s: {text}"
    );
    assert!(
        step_events >= steps_seen,
        "the page advanced {steps_seen} steps on only {step_events} step events: {text}"
    );
    assert!(
        delta("fieldDraws") > 0,
        "the page never redrew the field: {text}"
    );
    if let Err(e) = caught_up {
        anyhow::bail!("the page fell behind the server: {e}; {text}");
    }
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
