//! Load generator for the replay service: inserts/s and sampled items/s over gRPC.
//!
//! Phase 1 (insert): `--clients` clients each open one `Insert` stream with its own actor id,
//! send batches of `--batch` transitions with sequence numbers 1, 2, … and keep `--window`
//! unacknowledged batches in flight, for `--seconds`; acknowledged transitions count.
//! Phase 2 (sample): the same number of clients call `Sample(batch_size = --sample-batch)` in a
//! loop for `--seconds`; sampled transitions count.
//!
//! An item is one `Transition` with two embeddings of `--dim` float32 values plus action,
//! reward and done: `2 * 4 * dim + 12` bytes of payload. Each client has its own HTTP/2
//! connection. Phase times run from the moment every client is connected until the last one
//! has drained its in-flight calls.
//!
//! ```sh
//! cargo run --release -p pmp-replay --example replay_load -- \
//!     --addr http://127.0.0.1:50051 --clients 2 --dim 64 --batch 64 --seconds 10 --json
//! ```

use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use clap::Parser;
use pmp_proto::v1::replay_client::ReplayClient;
use pmp_proto::v1::{InsertBatch, SampleRequest, StatsRequest, Transition};
use tokio::sync::{Barrier, mpsc};
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::{Channel, Endpoint};

/// Largest gRPC message either side may decode (a large `--sample-batch` needs more than
/// tonic's 4 MiB default).
const MAX_MESSAGE_BYTES: usize = 256 << 20;

#[derive(Parser, Debug, Clone)]
#[command(about = "Insert and sample throughput of a PMP-DRL replay server")]
struct Args {
    /// Replay server address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    addr: String,
    /// Concurrent clients (one connection and one actor id each).
    #[arg(long, default_value_t = 2)]
    clients: usize,
    /// float32 values per embedding.
    #[arg(long, default_value_t = 64)]
    dim: usize,
    /// Transitions per InsertBatch.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Seconds per phase.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Transitions per Sample call.
    #[arg(long, default_value_t = 256)]
    sample_batch: u32,
    /// Unacknowledged batches each insert client keeps in flight.
    #[arg(long, default_value_t = 4)]
    window: usize,
    /// Tokio worker threads of the load generator (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Also print one JSON line with the results.
    #[arg(long)]
    json: bool,
}

/// Result of one phase over all clients.
#[derive(Debug, Default, Clone, Copy)]
struct PhaseResult {
    items: u64,
    calls: u64,
    seconds: f64,
}

impl PhaseResult {
    fn per_s(&self) -> f64 {
        if self.seconds > 0.0 { self.items as f64 / self.seconds } else { 0.0 }
    }
}

/// What one insert client saw.
#[derive(Debug, Default, Clone, Copy)]
struct InsertTally {
    /// Transitions in acknowledged batches.
    acked: u64,
    /// Transitions the server reported as stored.
    stored: u64,
    batches: u64,
    duplicates: u64,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    anyhow::ensure!(args.clients >= 1, "--clients must be at least 1");
    anyhow::ensure!(args.batch >= 1, "--batch must be at least 1");
    anyhow::ensure!(args.window >= 1, "--window must be at least 1");
    anyhow::ensure!(args.sample_batch >= 1, "--sample-batch must be at least 1");
    anyhow::ensure!(args.seconds > 0.0, "--seconds must be positive");
    let mut builder = tokio::runtime::Builder::new_multi_thread();
    if args.threads > 0 {
        builder.worker_threads(args.threads);
    }
    let runtime = builder.enable_all().build()?;
    runtime.block_on(run(args))
}

async fn run(args: Args) -> anyhow::Result<()> {
    let endpoint = Endpoint::from_shared(args.addr.clone())?
        .tcp_nodelay(true)
        .initial_stream_window_size(4 << 20)
        .max_frame_size(pmp_proto::MAX_FRAME_BYTES)
        .initial_connection_window_size(8 << 20)
        .connect_timeout(Duration::from_secs(5));
    let mut channels = Vec::with_capacity(args.clients);
    for _ in 0..args.clients {
        let channel = endpoint.connect().await.map_err(|e| {
            anyhow::Error::new(e).context(format!("cannot connect to {}", args.addr))
        })?;
        channels.push(channel);
    }
    let stats = client(channels[0].clone()).stats(StatsRequest {}).await?.into_inner();
    let phase = stats.phase;
    if stats.embedding_dim != 0 && stats.embedding_dim as usize != args.dim {
        anyhow::bail!(
            "the server holds embeddings of dim {}, not --dim {}; restart it or pass --dim {}",
            stats.embedding_dim,
            args.dim,
            stats.embedding_dim
        );
    }
    let item_bytes = 2 * 4 * args.dim + 12;
    let duration = Duration::from_secs_f64(args.seconds);

    let insert = insert_phase(&args, &channels, phase, duration).await?;
    let sample = sample_phase(&args, &channels, duration).await?;
    let after = client(channels[0].clone()).stats(StatsRequest {}).await?.into_inner();

    let mb = |r: &PhaseResult| r.per_s() * item_bytes as f64 / 1e6;
    println!(
        "replay load: {} clients, dim {} ({} B/item), insert batch {} (window {}), sample batch {}, {} s/phase",
        args.clients,
        args.dim,
        item_bytes,
        args.batch,
        args.window,
        args.sample_batch,
        args.seconds
    );
    println!(
        "{:<8} {:>12} {:>9} {:>9} {:>14} {:>10}",
        "phase", "items", "calls", "seconds", "items/s", "MB/s"
    );
    for (name, r) in [("insert", &insert), ("sample", &sample)] {
        println!(
            "{:<8} {:>12} {:>9} {:>9.2} {:>14.0} {:>10.1}",
            name,
            r.items,
            r.calls,
            r.seconds,
            r.per_s(),
            mb(r)
        );
    }
    println!(
        "server: size {} / capacity {}, inserts {}, samples {}, evictions {}, sampler {}",
        after.size, after.capacity, after.inserts, after.samples, after.evictions, after.sampler
    );
    if args.json {
        let line = serde_json::json!({
            "system": "pmp",
            "inserts_per_s": insert.per_s(),
            "samples_per_s": sample.per_s(),
            "item_bytes": item_bytes,
            "clients": args.clients,
            "dim": args.dim,
            "batch": args.batch,
            "sample_batch": args.sample_batch,
            "seconds": args.seconds,
            "window": args.window,
            "inserted": insert.items,
            "sampled": sample.items,
        });
        println!("{line}");
    }
    Ok(())
}

fn client(channel: Channel) -> ReplayClient<Channel> {
    ReplayClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// One batch of `batch` transitions with deterministic, client-specific float data.
fn template_batch(args: &Args, client_index: usize, actor_id: &str, phase: u32) -> InsertBatch {
    let mut state =
        0x9E37_79B9_7F4A_7C15_u64 ^ (client_index as u64).wrapping_mul(0xA24B_AED4_963E_E407);
    let mut next_f32 = move || {
        // xorshift64*: cheap, deterministic, not compressible to nothing.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        let x = state.wrapping_mul(0x2545_F491_4F6C_DD1D);
        (x >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    };
    let mut embedding = |dim: usize| -> Vec<u8> {
        let mut bytes = Vec::with_capacity(4 * dim);
        for _ in 0..dim {
            bytes.extend_from_slice(&next_f32().to_le_bytes());
        }
        bytes
    };
    let transitions = (0..args.batch)
        .map(|i| Transition {
            embedding: embedding(args.dim).into(),
            action: (i % 20) as u32,
            reward: i as f32 * 0.01,
            next_embedding: embedding(args.dim).into(),
            done: i % 50 == 49,
            priority: 0.0,
        })
        .collect();
    InsertBatch { actor_id: actor_id.to_owned(), sequence: 0, phase, transitions, timeout_ms: 0 }
}

async fn insert_phase(
    args: &Args,
    channels: &[Channel],
    phase: u32,
    duration: Duration,
) -> anyhow::Result<PhaseResult> {
    // Actor ids unique per run, so a second run against the same server starts fresh sequences.
    let run_id = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis()).unwrap_or(0);
    let barrier = Arc::new(Barrier::new(channels.len() + 1));
    let mut tasks = Vec::new();
    for (i, channel) in channels.iter().enumerate() {
        let actor_id = format!("replay-load-{}-{run_id}-{i}", std::process::id());
        let template = template_batch(args, i, &actor_id, phase);
        let (client, barrier, window) = (client(channel.clone()), barrier.clone(), args.window);
        tasks.push(tokio::spawn(insert_client(client, template, window, duration, barrier)));
    }
    barrier.wait().await;
    let start = Instant::now();
    let mut total = InsertTally::default();
    for task in tasks {
        let tally = task.await??;
        total.acked += tally.acked;
        total.stored += tally.stored;
        total.batches += tally.batches;
        total.duplicates += tally.duplicates;
    }
    let seconds = start.elapsed().as_secs_f64();
    if total.stored != total.acked || total.duplicates > 0 {
        eprintln!(
            "warning: {} transitions acknowledged, {} stored, {} duplicate batches",
            total.acked, total.stored, total.duplicates
        );
    }
    Ok(PhaseResult { items: total.acked, calls: total.batches, seconds })
}

async fn insert_client(
    mut client: ReplayClient<Channel>,
    template: InsertBatch,
    window: usize,
    duration: Duration,
    barrier: Arc<Barrier>,
) -> anyhow::Result<InsertTally> {
    let per_batch = template.transitions.len() as u64;
    let batch = |sequence: u64| {
        let mut b = template.clone();
        b.sequence = sequence;
        b
    };
    // Encoding happens as the stream is polled; clones are made ahead so the clock measures
    // the service, not the template copies, as far as the window allows.
    let (tx, rx) = mpsc::channel::<InsertBatch>(window);
    barrier.wait().await;
    let deadline = Instant::now() + duration;
    // The first window goes in before the call, so a server that waits for the first message
    // before answering the headers cannot deadlock us.
    let mut sent = 0u64;
    for _ in 0..window {
        sent += 1;
        tx.send(batch(sent)).await.map_err(|_| anyhow::anyhow!("insert stream closed"))?;
    }
    let mut acks = client.insert(ReceiverStream::new(rx)).await?.into_inner();
    let mut tx = Some(tx);
    let mut tally = InsertTally::default();
    let mut acked_sequence = 0u64;
    while acked_sequence < sent {
        let Some(ack) = acks.message().await? else {
            anyhow::bail!("server closed the insert stream at sequence {acked_sequence} of {sent}");
        };
        anyhow::ensure!(
            ack.sequence > acked_sequence && ack.sequence <= sent,
            "acknowledgement out of order: {} after {acked_sequence} (sent {sent})",
            ack.sequence
        );
        tally.batches += ack.sequence - acked_sequence;
        tally.acked += (ack.sequence - acked_sequence) * per_batch;
        tally.stored += u64::from(ack.stored);
        tally.duplicates += u64::from(ack.duplicate);
        acked_sequence = ack.sequence;
        if Instant::now() < deadline {
            if let Some(tx) = &tx {
                while sent - acked_sequence < window as u64 {
                    sent += 1;
                    tx.send(batch(sent))
                        .await
                        .map_err(|_| anyhow::anyhow!("insert stream closed"))?;
                }
            }
        } else {
            // Past the deadline: send nothing more, drain what is in flight.
            tx = None;
        }
    }
    drop(tx);
    Ok(tally)
}

async fn sample_phase(
    args: &Args,
    channels: &[Channel],
    duration: Duration,
) -> anyhow::Result<PhaseResult> {
    let barrier = Arc::new(Barrier::new(channels.len() + 1));
    let mut tasks = Vec::new();
    for channel in channels {
        let (client, barrier) = (client(channel.clone()), barrier.clone());
        let expected_bytes = 4 * args.dim;
        tasks.push(tokio::spawn(sample_client(
            client,
            args.sample_batch,
            expected_bytes,
            duration,
            barrier,
        )));
    }
    barrier.wait().await;
    let start = Instant::now();
    let (mut items, mut calls) = (0, 0);
    for task in tasks {
        let (i, c) = task.await??;
        items += i;
        calls += c;
    }
    Ok(PhaseResult { items, calls, seconds: start.elapsed().as_secs_f64() })
}

async fn sample_client(
    mut client: ReplayClient<Channel>,
    batch_size: u32,
    expected_bytes: usize,
    duration: Duration,
    barrier: Arc<Barrier>,
) -> anyhow::Result<(u64, u64)> {
    barrier.wait().await;
    let deadline = Instant::now() + duration;
    let (mut items, mut calls) = (0u64, 0u64);
    while Instant::now() < deadline {
        let batch = client.sample(SampleRequest { batch_size, timeout_ms: 0 }).await?.into_inner();
        anyhow::ensure!(
            batch.transitions.len() == batch_size as usize,
            "Sample returned {} transitions, asked for {batch_size}",
            batch.transitions.len()
        );
        if calls == 0 {
            let t = &batch.transitions[0];
            anyhow::ensure!(
                t.embedding.len() == expected_bytes && t.next_embedding.len() == expected_bytes,
                "sampled embeddings of {} and {} bytes, expected {expected_bytes}",
                t.embedding.len(),
                t.next_embedding.len()
            );
        }
        items += batch.transitions.len() as u64;
        calls += 1;
    }
    Ok((items, calls))
}
