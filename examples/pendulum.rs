//! Example data: gymnasium's `Pendulum-v1`, simulated exactly, with a scripted expert and a
//! weaker "medium" policy.
//!
//! ```text
//! cargo run --release --example pendulum                 # writes examples/data/*.parquet
//! cargo run --release --example pendulum -- returns      # mean returns of expert, medium, random
//! echo '{"theta":1.0,"theta_dot":0.0,"actions":[0.5]}' | cargo run --example pendulum -- replay
//! ```
//!
//! The dynamics follow gymnasium 1.0's `PendulumEnv.step` line by line (g = 10, m = l = 1,
//! dt = 0.05, torque clipped to +-2, speed to +-8), including its float32 arithmetic on the
//! action terms, so that the evaluation harness can check parity with the real environment
//! (`eval/tests`, through the `replay` mode) and evaluate policies trained on this data there.

use std::f64::consts::PI;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch,
};
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f32 = 2.0;
const DT: f64 = 0.05;
const G: f64 = 10.0;
const EPISODE_STEPS: usize = 200;

fn angle_normalize(x: f64) -> f64 {
    // Python's % takes the sign of the divisor; rem_euclid does the same.
    (x + PI).rem_euclid(2.0 * PI) - PI
}

#[derive(Clone, Copy, Debug)]
struct Pendulum {
    theta: f64,
    theta_dot: f64,
}

impl Pendulum {
    /// gymnasium's reset: theta ~ U(-pi, pi), theta_dot ~ U(-1, 1).
    fn reset(rng: &mut ChaCha8Rng) -> Self {
        Pendulum { theta: rng.random_range(-PI..PI), theta_dot: rng.random_range(-1.0..1.0) }
    }

    fn observation(&self) -> [f32; 3] {
        [self.theta.cos() as f32, self.theta.sin() as f32, self.theta_dot as f32]
    }

    /// One step; returns the reward. `action` is float32 as the environment receives it.
    fn step(&mut self, action: f32) -> f32 {
        let u = action.clamp(-MAX_TORQUE, MAX_TORQUE);
        // numpy keeps `.001 * u**2` and `3.0 / (m * l**2) * u` in float32 (u is float32 and
        // Python floats are weak scalars), then widens when adding float64 terms.
        let action_cost = (0.001f32 * (u * u)) as f64;
        let costs =
            angle_normalize(self.theta).powi(2) + 0.1 * self.theta_dot.powi(2) + action_cost;
        let torque_term = (3.0f32 * u) as f64;
        let new_theta_dot = (self.theta_dot
            + (3.0 * G / 2.0 * self.theta.sin() + torque_term) * DT)
            .clamp(-MAX_SPEED, MAX_SPEED);
        self.theta += new_theta_dot * DT;
        self.theta_dot = new_theta_dot;
        (-costs) as f32
    }
}

/// Gains of the scripted controller: energy pumping, then PD balance near the top.
#[derive(Clone, Copy)]
struct Controller {
    energy_gain: f64,
    kp: f64,
    kd: f64,
    capture_angle: f64,
    noise: f64,
}

const EXPERT: Controller =
    Controller { energy_gain: 1.0, kp: 10.0, kd: 2.0, capture_angle: 0.5, noise: 0.0 };
/// Weak pumping, soft balance and noisy torque: about a third of the expert's normalised return.
const MEDIUM: Controller =
    Controller { energy_gain: 0.15, kp: 5.5, kd: 0.3, capture_angle: 0.2, noise: 1.0 };

impl Controller {
    fn act(&self, p: &Pendulum, rng: &mut ChaCha8Rng) -> f32 {
        let angle = angle_normalize(p.theta);
        // Energy of the free pendulum (thddot = 15 sin th): E = thdot^2 / 2 + 15 cos th; upright = 15.
        let energy = 0.5 * p.theta_dot.powi(2) + 15.0 * p.theta.cos();
        let u = if angle.abs() < self.capture_angle && p.theta_dot.abs() < 4.0 {
            -(self.kp * angle + self.kd * p.theta_dot)
        } else if p.theta_dot.abs() < 1e-3 && energy < 15.0 {
            2.0
        } else {
            self.energy_gain * (15.0 - energy) * p.theta_dot.signum()
        };
        let noisy = u + self.noise * rng.sample::<f64, _>(StandardNormal);
        (noisy as f32).clamp(-MAX_TORQUE, MAX_TORQUE)
    }
}

#[derive(Default)]
struct Columns {
    obs: Vec<f32>,
    act: Vec<f32>,
    rewards: Vec<f32>,
    terminals: Vec<bool>,
    timeouts: Vec<bool>,
    episode: Vec<i64>,
}

/// Rolls out one 200-step episode (Pendulum never terminates; the time limit truncates it).
fn episode(policy: Option<&Controller>, seed: u64, id: i64, out: &mut Columns) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut pendulum = Pendulum::reset(&mut rng);
    let mut ret = 0.0;
    for t in 0..EPISODE_STEPS {
        out.obs.extend(pendulum.observation());
        let action = match policy {
            Some(c) => c.act(&pendulum, &mut rng),
            None => rng.random_range(-MAX_TORQUE..MAX_TORQUE),
        };
        let reward = pendulum.step(action);
        ret += reward as f64;
        out.act.push(action);
        out.rewards.push(reward);
        out.terminals.push(false);
        out.timeouts.push(t + 1 == EPISODE_STEPS);
        out.episode.push(id);
    }
    ret
}

fn vectors(values: Vec<f32>, width: i32) -> ArrayRef {
    let field = Arc::new(Field::new("item", DataType::Float32, false));
    Arc::new(FixedSizeListArray::new(field, width, Arc::new(Float32Array::from(values)), None))
}

fn write(path: &Path, c: Columns) -> Result<(), Box<dyn std::error::Error>> {
    let item = || Arc::new(Field::new("item", DataType::Float32, false));
    let schema = Arc::new(Schema::new(vec![
        Field::new("observations", DataType::FixedSizeList(item(), 3), false),
        Field::new("actions", DataType::FixedSizeList(item(), 1), false),
        Field::new("rewards", DataType::Float32, false),
        Field::new("terminals", DataType::Boolean, false),
        Field::new("timeouts", DataType::Boolean, false),
        Field::new("episode_id", DataType::Int64, false),
    ]));
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            vectors(c.obs, 3),
            vectors(c.act, 1),
            Arc::new(Float32Array::from(c.rewards)),
            Arc::new(BooleanArray::from(c.terminals)),
            Arc::new(BooleanArray::from(c.timeouts)),
            Arc::new(Int64Array::from(c.episode)),
        ],
    )?;
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(3)?))
        .set_max_row_group_row_count(Some(10_000))
        .build();
    let mut writer = ArrowWriter::try_new(File::create(path)?, schema, Some(props))?;
    writer.write(&batch)?;
    writer.close()?;
    Ok(())
}

fn stats(returns: &[f64]) -> (f64, f64) {
    let n = returns.len() as f64;
    let mean = returns.iter().sum::<f64>() / n;
    (mean, (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt())
}

fn generate(
    out_dir: &Path,
    medium: usize,
    expert: usize,
    small: usize,
    seed: u64,
) -> Result<(), Box<dyn std::error::Error>> {
    std::fs::create_dir_all(out_dir)?;
    let mut data = Columns::default();
    let mut returns = (Vec::new(), Vec::new());
    for i in 0..medium {
        returns.0.push(episode(Some(&MEDIUM), seed * 1_000_003 + i as u64, i as i64, &mut data));
    }
    for i in 0..expert {
        let id = (medium + i) as i64;
        returns.1.push(episode(Some(&EXPERT), seed * 1_000_003 + 10_000 + i as u64, id, &mut data));
    }
    let path = out_dir.join("pendulum-medium-expert.parquet");
    write(&path, data)?;
    let (m, e) = (stats(&returns.0), stats(&returns.1));
    println!(
        "{}: {medium} medium (return {:.1} +- {:.1}) + {expert} expert (return {:.1} +- {:.1}) episodes",
        path.display(),
        m.0,
        m.1,
        e.0,
        e.1
    );
    // D_E: expert episodes from seeds the dataset never uses.
    let mut small_data = Columns::default();
    for i in 0..small {
        episode(Some(&EXPERT), seed * 1_000_003 + 500_000 + i as u64, i as i64, &mut small_data);
    }
    let path = out_dir.join("pendulum-expert.parquet");
    write(&path, small_data)?;
    println!("{}: {small} expert episodes", path.display());
    Ok(())
}

fn returns(episodes: usize) {
    for (name, policy) in [("expert", Some(&EXPERT)), ("medium", Some(&MEDIUM)), ("random", None)] {
        let mut sink = Columns::default();
        let r: Vec<f64> =
            (0..episodes).map(|i| episode(policy, 900_000 + i as u64, 0, &mut sink)).collect();
        let (mean, std) = stats(&r);
        println!(
            "{{\"policy\": \"{name}\", \"episodes\": {episodes}, \"mean\": {mean:.3}, \"std\": {std:.3}}}"
        );
    }
}

/// Reads `{"theta", "theta_dot", "actions"}` on stdin, prints observations before each action
/// and the rewards, as JSON.
fn replay() -> Result<(), Box<dyn std::error::Error>> {
    let mut input = String::new();
    std::io::stdin().read_to_string(&mut input)?;
    let request: serde_json::Value = serde_json::from_str(&input)?;
    let mut p = Pendulum {
        theta: request["theta"].as_f64().ok_or("missing theta")?,
        theta_dot: request["theta_dot"].as_f64().ok_or("missing theta_dot")?,
    };
    let actions: Vec<f32> = request["actions"]
        .as_array()
        .ok_or("missing actions")?
        .iter()
        .map(|a| a.as_f64().unwrap_or(0.0) as f32)
        .collect();
    let mut observations = Vec::new();
    let mut rewards = Vec::new();
    for a in actions {
        observations.push(p.observation().to_vec());
        rewards.push(p.step(a));
    }
    println!("{}", serde_json::json!({ "observations": observations, "rewards": rewards }));
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let flag = |name: &str, default: &str| -> String {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
            .unwrap_or_else(|| default.to_string())
    };
    match args.first().map(String::as_str) {
        Some("replay") => replay(),
        Some("returns") => {
            returns(flag("--episodes", "100").parse()?);
            Ok(())
        }
        Some("--help") | Some("-h") => {
            println!(
                "usage: pendulum [generate] [--out-dir DIR] [--medium N] [--expert N] [--expert-small N] [--seed S] | returns [--episodes N] | replay"
            );
            Ok(())
        }
        _ => generate(
            &PathBuf::from(flag("--out-dir", "examples/data")),
            flag("--medium", "100").parse()?,
            flag("--expert", "100").parse()?,
            flag("--expert-small", "10").parse()?,
            flag("--seed", "0").parse()?,
        ),
    }
}
