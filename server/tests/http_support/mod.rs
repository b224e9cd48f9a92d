//! Shared by the `http_*` tests: the real `clarity-server` binary on 127.0.0.1 with an ephemeral
//! port, a blocking client, and scripted agents. The server is started by
//! [`clarity_server::process::ServerProcess`], the workspace's one launcher of a server process
//! (the sim's demo and the end-to-end tests use it too, through `clarity_sim::launch`): started, it
//! has reported its address and admin token and answers `/healthz`; dropped, it is stopped
//! (SIGTERM, so that it removes its temporary database; SIGKILL after 10 s).
#![allow(dead_code)]

use std::time::Duration;

use clarity_server::process::ServerProcess;
use reqwest::StatusCode;
use reqwest::blocking::{Client, Response};
use serde::de::DeserializeOwned;
use serde_json::{Value, json};

/// A running server, stopped on drop.
pub struct Server {
    process: ServerProcess,
    pub base: String,
    pub admin: String,
    pub client: Client,
}

/// The answer of a request: status and JSON body (`Null` if empty or not JSON).
#[derive(Debug)]
pub struct Answer {
    pub status: StatusCode,
    pub body: Value,
}

impl Answer {
    fn of(r: Response) -> Answer {
        let status = r.status();
        let text = r.text().unwrap_or_default();
        let body = serde_json::from_str(&text).unwrap_or(Value::Null);
        Answer { status, body }
    }

    pub fn ok(self) -> Value {
        assert!(self.status.is_success(), "{:?}", self);
        self.body
    }

    pub fn parse<T: DeserializeOwned>(self) -> T {
        serde_json::from_value(self.ok()).expect("response shape")
    }

    /// Asserts a refusal with this status naming this field.
    pub fn refused(&self, status: u16, field: Option<&str>) {
        assert_eq!(self.status.as_u16(), status, "{self:?}");
        assert!(self.body["error"].is_string(), "{self:?}");
        if let Some(f) = field {
            assert_eq!(self.body["field"], f, "{self:?}");
        }
    }
}

impl Server {
    /// Starts the server with `args` (after `--bind 127.0.0.1:0`); it has reported its address
    /// and admin token and answers `/healthz`. Its log goes to this stderr.
    pub fn start(args: &[&str]) -> Server {
        let args: Vec<String> = ["--bind", "127.0.0.1:0"]
            .iter()
            .chain(args)
            .map(|a| a.to_string())
            .collect();
        // A `&str` here, a `PathBuf` in the `http_load` example (which shadows `env!`).
        let bin = env!("CARGO_BIN_EXE_clarity-server");
        let process = ServerProcess::start(bin.as_ref(), &args, false)
            .unwrap_or_else(|e| panic!("start clarity-server: {e}"));
        let client = Client::builder()
            .timeout(Duration::from_secs(60))
            .build()
            .unwrap();
        Server {
            base: process.url.clone(),
            admin: process.admin_token.clone(),
            client,
            process,
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub fn pid(&self) -> u32 {
        self.process.pid()
    }

    pub fn get(&self, path: &str) -> Answer {
        Answer::of(self.client.get(self.url(path)).send().expect("GET"))
    }

    pub fn get_raw(&self, path: &str) -> Response {
        self.client.get(self.url(path)).send().expect("GET")
    }

    pub fn send(
        &self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: Option<&Value>,
    ) -> Answer {
        let mut req = self.client.request(method.parse().unwrap(), self.url(path));
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        if let Some(b) = body {
            req = req.json(b);
        }
        Answer::of(req.send().expect("request"))
    }

    pub fn send_text(&self, method: &str, path: &str, token: Option<&str>, body: &str) -> Answer {
        let mut req = self
            .client
            .request(method.parse().unwrap(), self.url(path))
            .header("content-type", "application/json")
            .body(body.to_string());
        if let Some(t) = token {
            req = req.bearer_auth(t);
        }
        Answer::of(req.send().expect("request"))
    }

    pub fn admin(&self, method: &str, path: &str, body: Option<&Value>) -> Answer {
        self.send(method, path, Some(&self.admin.clone()), body)
    }

    /// Creates a mission; returns its id.
    pub fn mission(&self, spec: &Value) -> u64 {
        let v = self.admin("POST", "/api/missions", Some(spec)).ok();
        v["id"].as_u64().expect("mission id")
    }

    /// Registers an agent.
    pub fn agent(&self, mission: u64) -> AgentClient {
        let v = self
            .admin(
                "POST",
                &format!("/api/missions/{mission}/agents"),
                Some(&json!({})),
            )
            .ok();
        AgentClient {
            base: self.base.clone(),
            client: self.client.clone(),
            mission,
            agent: v["agent"].as_u64().unwrap() as u32,
            token: v["token"].as_str().unwrap().to_string(),
        }
    }
}

/// A small mission: 1000 × 800 m, 100 m grid (10 × 8 cells), Matérn-1/2 in time and space,
/// two components, ΔT = 5 s, lockstep with `deadline_s`.
pub fn spec(deadline_s: f64) -> Value {
    json!({
        "name": "test",
        "domain": {"x0_m": 0.0, "y0_m": 0.0, "width_m": 1000.0, "height_m": 800.0},
        "grid": {"dx_m": 100.0, "dy_m": 100.0},
        "model": {
            "temporal": {"kind": "matern12", "sigma": 2.0, "lengthscale_s": 600.0},
            "spatial": {"kind": "matern12", "lengthscale_m": 300.0},
            "noise_std": 0.5,
            "components": 2
        },
        "sample_period_s": 5.0,
        "target": {"default": 0.7, "regions": [
            {"x0_m": 0.0, "y0_m": 0.0, "width_m": 300.0, "height_m": 300.0, "target": 0.9}
        ]},
        "safety": {
            "no_fly": [{"kind": "circle", "center": [500.0, 700.0], "radius_m": 50.0}],
            "separation_m": 20.0,
            "base": [50.0, 50.0]
        },
        "clock": {"mode": "lockstep", "deadline_s": deadline_s}
    })
}

/// A scripted agent.
#[derive(Clone)]
pub struct AgentClient {
    pub base: String,
    pub client: Client,
    pub mission: u64,
    pub agent: u32,
    pub token: String,
}

impl AgentClient {
    fn url(&self, path: &str) -> String {
        format!("{}/api/missions/{}{path}", self.base, self.mission)
    }

    pub fn send(&self, method: &str, path: &str, body: &Value) -> Answer {
        Answer::of(
            self.client
                .request(method.parse().unwrap(), self.url(path))
                .bearer_auth(&self.token)
                .json(body)
                .send()
                .expect("request"),
        )
    }

    /// Waits for step k (the server long-polls; 204 means ask again).
    pub fn step(&self, k: u64) -> Value {
        for _ in 0..10 {
            let r = self
                .client
                .get(self.url(&format!("/steps/{k}")))
                .send()
                .expect("GET step");
            if r.status() == StatusCode::NO_CONTENT {
                continue;
            }
            return Answer::of(r).ok();
        }
        panic!("step {k} never became ready");
    }

    pub fn propose(&self, k: u64, plan: Value) -> Answer {
        self.send(
            "POST",
            &format!("/agents/{}/proposals", self.agent),
            &json!({"step": k, "plan": plan}),
        )
    }

    /// Posts readings `(sequence, time, position, values)` reported as step `step`.
    pub fn measure(
        &self,
        step: Option<u64>,
        readings: &[(u64, f64, [f64; 2], [f64; 2])],
    ) -> Answer {
        let readings: Vec<Value> = readings
            .iter()
            .map(|(s, t, p, v)| json!({"sequence": s, "time": t, "position": p, "values": v}))
            .collect();
        self.send(
            "POST",
            "/measurements",
            &json!({"agent": self.agent, "step": step, "readings": readings}),
        )
    }

    pub fn rejoin(&self) -> Answer {
        self.send(
            "POST",
            &format!("/agents/{}/rejoin", self.agent),
            &json!({}),
        )
    }
}

/// A straight plan from `a` to `b` over `n` one-second segments from `t0`, resting at `b`.
pub fn line_plan(t0: f64, a: [f64; 2], b: [f64; 2], n: usize, tube: f64) -> Value {
    let positions: Vec<[f64; 2]> = (0..=n)
        .map(|i| {
            let s = i as f64 / n as f64;
            [a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1])]
        })
        .collect();
    json!({
        "track": {"t0": t0, "dt": 1.0, "positions": positions, "rest": {"center": b, "radius": 0.0}},
        "tube_radius": tube
    })
}

/// f64 values of a JSON array.
pub fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}
