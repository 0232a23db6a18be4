//! The recorder's journal, from which a recorder killed mid-run and started again with
//! `--rejoin` goes on: `OUT/recorder.journal`, one JSON line per scan record released, per
//! particle snapshot, per rejoin heard, and one when the source's end of the schedule was
//! heard, appended as they come (a line is one write: a kill leaves at most a torn last
//! line, which is left aside on reading). Its first line names the run and seed; a journal
//! of another run is refused.
//!
//! Restarted, the recorder takes the journal's records as released and waits for the next
//! scan; it asks the world for the truths it missed (`truth?from=<scan>`), and the channel
//! sends it the latest link counts on seeing it back. What else it missed while down (the
//! AUVs' navigation, contacts, summaries and plans of those scans) nobody keeps: those rows
//! are left out, counted in `missing_rows` as an AUV's gap is, and the run is written at
//! the end as usual, every file (CSV, figures, `run.mcap`) whole from the journal's records
//! and those after it. The journal is removed once the files are written.

use std::io::Write;
use std::path::{Path, PathBuf};

use auvnet_science::engine::{RejoinRecord, ScanRecord, Snapshot};
use serde::{Deserialize, Serialize};

use crate::net::{NodeConfig, NodeError};

/// The journal file in the output folder `out`.
pub fn path(out: &Path) -> PathBuf {
    out.join("recorder.journal")
}

#[derive(Debug, Serialize, Deserialize, PartialEq)]
struct Head {
    run: String,
    seed: u64,
}

/// One line of the journal after the first.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub enum Entry {
    Record(ScanRecord),
    Snapshot(Snapshot),
    Rejoin(RejoinRecord),
    /// The source's end of the schedule was heard, at its last scan `scan` (the run's),
    /// with the records of scans up to `journaled` already in the journal (the last
    /// records may follow it: they are released after the end when their summaries come
    /// late). Read back, an End whose scan is not the run's last, whose `journaled` is not
    /// the last record before it (the recorder journals every record released before it
    /// writes the End), or a second one, is refused naming its line: a restarted recorder
    /// that took it would end the run early.
    End {
        scan: u64,
        journaled: u64,
    },
}

/// What a journal held.
#[derive(Debug, Clone, Default)]
pub struct Resumed {
    pub records: Vec<ScanRecord>,
    pub snapshots: Vec<Snapshot>,
    pub rejoins: Vec<RejoinRecord>,
    pub ended: bool,
    /// A torn last line left aside.
    pub torn: bool,
    /// The bytes of whole lines.
    whole: u64,
}

/// The journal being written.
pub struct Journal {
    path: PathBuf,
    file: std::fs::File,
}

impl Journal {
    /// Opens the journal in `out`: with `resume`, reads what it holds and appends to it;
    /// without, starts it afresh.
    pub fn open(
        out: &Path,
        node: &NodeConfig,
        resume: bool,
    ) -> Result<(Self, Option<Resumed>), NodeError> {
        let path = path(out);
        let err = |source| NodeError::Write {
            path: path.clone(),
            source,
        };
        std::fs::create_dir_all(out).map_err(err)?;
        let head = Head {
            run: node.run.to_string(),
            seed: node.seed,
        };
        let resumed = if resume {
            read(&path, &head, node.scenario.scans)?
        } else {
            None
        };
        let mut file = std::fs::OpenOptions::new()
            .create(true)
            .append(resumed.is_some())
            .write(true)
            .truncate(resumed.is_none())
            .open(&path)
            .map_err(err)?;
        match &resumed {
            None => {
                let mut line =
                    serde_json::to_vec(&head).map_err(|e| NodeError::Output(e.to_string()))?;
                line.push(b'\n');
                file.write_all(&line).map_err(err)?;
            }
            // What follows starts where the whole lines end.
            Some(r) if r.torn => file.set_len(r.whole).map_err(err)?,
            Some(_) => {}
        }
        Ok((Self { path, file }, resumed))
    }

    /// Appends `entries`, one line each, in one write.
    pub fn append(&mut self, entries: &[Entry]) -> Result<(), NodeError> {
        if entries.is_empty() {
            return Ok(());
        }
        let mut bytes = Vec::new();
        for entry in entries {
            serde_json::to_writer(&mut bytes, entry)
                .map_err(|e| NodeError::Output(e.to_string()))?;
            bytes.push(b'\n');
        }
        self.file
            .write_all(&bytes)
            .map_err(|source| NodeError::Write {
                path: self.path.clone(),
                source,
            })
    }

    /// Removes the journal (the run's files are written).
    pub fn remove(self) {
        if let Err(e) = std::fs::remove_file(&self.path) {
            tracing::warn!(path = %self.path.display(), error = %e, "could not remove the journal");
        }
    }
}

/// The journal at `path`, if there is one of this run (`head`); another run's is an error
/// (its records must not be mixed with this one's).
fn read(path: &Path, head: &Head, scans: u64) -> Result<Option<Resumed>, NodeError> {
    let text = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(source) => {
            return Err(NodeError::Write {
                path: path.to_owned(),
                source,
            })
        }
    };
    let mut resumed = Resumed::default();
    let mut at = 0;
    let mut number = 0;
    while at < text.len() {
        number += 1;
        let end = text[at..].iter().position(|&b| b == b'\n').map(|i| at + i);
        let line = &text[at..end.unwrap_or(text.len())];
        if number == 1 {
            match (serde_json::from_slice::<Head>(line), end) {
                // Killed before its first line was whole: nothing in it.
                (_, None) => return Ok(None),
                (Ok(h), Some(_)) if &h == head => {}
                (Ok(h), Some(_)) => {
                    return Err(NodeError::Output(format!(
                        "{}: the journal of run {} seed {}, not of this run (move it away to start afresh)",
                        path.display(),
                        h.run,
                        h.seed
                    )))
                }
                // A whole first line that is not a journal's head: not ours to wipe.
                (Err(e), Some(_)) => {
                    return Err(NodeError::Output(format!(
                        "{} line 1: not the head of a recorder journal ({e}); move it away to record afresh",
                        path.display()
                    )))
                }
            }
        } else {
            match (serde_json::from_slice::<Entry>(line), end) {
                (Ok(Entry::Record(r)), Some(_)) => {
                    let last = resumed.records.last().map_or(0, |l| l.scan);
                    if r.scan == 0 || r.scan > scans || r.scan <= last {
                        return Err(NodeError::Output(format!(
                            "{} line {number}: a record of scan {} (after scan {last}) in a run of {scans} scans",
                            path.display(),
                            r.scan
                        )));
                    }
                    resumed.records.push(r)
                }
                (Ok(Entry::Snapshot(s)), Some(_)) => resumed.snapshots.push(s),
                (Ok(Entry::Rejoin(r)), Some(_)) => resumed.rejoins.push(r),
                (Ok(Entry::End { scan, journaled }), Some(_)) => {
                    let last = resumed.records.last().map_or(0, |l| l.scan);
                    let problem = if resumed.ended {
                        Some("a second end of the schedule".to_owned())
                    } else if scan != scans {
                        Some(format!(
                            "an end of the schedule at scan {scan} in a run of {scans} scans"
                        ))
                    } else if journaled != last {
                        Some(format!(
                            "an end of the schedule after the record of scan {journaled}, \
                             but the records before it reach scan {last}"
                        ))
                    } else {
                        None
                    };
                    if let Some(problem) = problem {
                        return Err(NodeError::Output(format!(
                            "{} line {number}: {problem}",
                            path.display()
                        )));
                    }
                    resumed.ended = true;
                }
                // The last line, cut short by the kill: left aside (and cut off).
                (_, None) => {
                    resumed.torn = true;
                    break;
                }
                (Err(e), Some(_)) => {
                    return Err(NodeError::Output(format!(
                        "{} line {number}: {e}",
                        path.display()
                    )))
                }
            }
        }
        resumed.whole = end.map_or(at, |e| e + 1) as u64;
        at = end.map_or(text.len(), |e| e + 1);
    }
    Ok(Some(resumed))
}

/// The journal's part of the recorder's loop: what was released since the last call
/// (`written`: records and snapshots already in the journal) goes in.
pub fn sync(
    journal: &mut Journal,
    recording: &crate::recording::Recording,
    written: &mut (usize, usize),
) -> Result<(), NodeError> {
    let records = &recording.records()[written.0..];
    let snapshots = &recording.snapshots()[written.1..];
    let entries: Vec<Entry> = records
        .iter()
        .cloned()
        .map(Entry::Record)
        .chain(snapshots.iter().cloned().map(Entry::Snapshot))
        .collect();
    journal.append(&entries)?;
    *written = (recording.records().len(), recording.snapshots().len());
    Ok(())
}

/// The truths the world has out from scan `from` on (its answer to `truth?from=<scan>`),
/// checked as the ones it publishes are; empty if no world answers within `wait`.
pub async fn missed_truths(
    session: &zenoh::Session,
    node: &NodeConfig,
    from: u64,
    intake: &mut crate::net::Intake,
    wait: std::time::Duration,
) -> Result<Vec<auvnet_msgs::Envelope<auvnet_msgs::Truth>>, NodeError> {
    use auvnet_msgs::Topic;
    let selector = format!("{}?from={from}", Topic::Truth.key(&node.run));
    let replies = session
        .get(selector.as_str())
        .target(zenoh::query::QueryTarget::All)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(wait)
        .await
        .map_err(crate::net::zerr)?;
    let mut truths = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else { continue };
        let bytes = sample.payload().to_bytes();
        if let Some(m) = intake.take::<auvnet_msgs::Truth>(&Topic::Truth, &bytes) {
            truths.push(m);
        }
    }
    Ok(truths)
}

/// How long a restarted recorder waits for the world's truths.
const TRUTHS_WAIT: std::time::Duration = std::time::Duration::from_millis(1500);

/// Where a recorder's journal stands.
#[derive(Debug, Default)]
pub struct Journaled {
    /// Records and snapshots in the journal.
    pub written: (usize, usize),
    /// The end of the schedule was heard before a restart.
    pub ended: bool,
    /// Taken up from a journal, and the world's truths not had yet.
    pub needs_truths: bool,
}

/// The recorder's start: its journal opened (afresh, or with `rejoin` taken up into
/// `recording` and `rejoins`, and the truths it missed asked of the world).
pub async fn take_up(
    out: &Path,
    node: &NodeConfig,
    rejoin: bool,
    session: &zenoh::Session,
    recording: &mut crate::recording::Recording,
    rejoins: &mut Vec<RejoinRecord>,
    intake: &mut crate::net::Intake,
) -> Result<(Journal, Journaled), NodeError> {
    let (journal, resumed) = Journal::open(out, node, rejoin)?;
    let Some(resumed) = resumed else {
        if rejoin {
            tracing::info!(path = %path(out).display(), "no journal: recording from the start");
        }
        return Ok((journal, Journaled::default()));
    };
    let mut journaled = Journaled {
        written: (resumed.records.len(), resumed.snapshots.len()),
        ended: resumed.ended,
        needs_truths: true,
    };
    recording.resume(resumed.records, resumed.snapshots);
    *rejoins = resumed.rejoins;
    // The gaps of the AUVs that rejoined before the restart hold back no release either.
    for r in rejoins.iter() {
        recording.on_rejoin(r.auv, r.scan);
    }
    tracing::info!(
        next = recording.next_scan(),
        ended = resumed.ended,
        torn = resumed.torn,
        "resumed from the journal: rows of the scans it was down that nobody replays are left out"
    );
    fetch_truths(&mut journaled, session, node, recording, intake).await?;
    Ok((journal, journaled))
}

/// Asks the world for the truths a restarted recorder missed, if it has none of them yet;
/// again (the caller's turn) when the world's token is seen and before the finish, since a
/// session just opened may not reach the world yet.
pub async fn fetch_truths(
    journaled: &mut Journaled,
    session: &zenoh::Session,
    node: &NodeConfig,
    recording: &mut crate::recording::Recording,
    intake: &mut crate::net::Intake,
) -> Result<(), NodeError> {
    if !journaled.needs_truths {
        return Ok(());
    }
    let from = recording.next_scan();
    let truths = missed_truths(session, node, from, intake, TRUTHS_WAIT).await?;
    tracing::info!(from, truths = truths.len(), "the world's truths it missed");
    journaled.needs_truths = truths.is_empty();
    for m in truths {
        let hits = m
            .body
            .target_contacts
            .iter()
            .map(|t| (t.auv, t.contact as usize));
        recording.on_truth(
            m.header.scan,
            m.body.target.map(crate::convert::state_from_wire),
            hits,
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn head() -> Head {
        Head {
            run: "r".into(),
            seed: 3,
        }
    }

    fn journal(name: &str, text: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("auvnet-journal-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("recorder.journal");
        std::fs::write(&file, text).unwrap();
        file
    }

    #[test]
    fn a_whole_first_line_that_is_no_head_is_refused_naming_line_1() {
        let file = journal("garbage", "garbage\n");
        let e = read(&file, &head(), 10).unwrap_err().to_string();
        assert!(
            e.contains("line 1") && e.contains("recorder.journal"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(file.parent().unwrap());
    }

    /// A journal of `records` (scans 1..), a head first, with `end` (an End entry's
    /// JSON) after the first `end_after` records.
    fn with_end(name: &str, records: u64, end_after: u64, end: &str) -> PathBuf {
        let mut text = "{\"run\":\"r\",\"seed\":3}\n".to_owned();
        for scan in 1..=records {
            if scan == end_after + 1 {
                text.push_str(end);
                text.push('\n');
            }
            let record = Entry::Record(ScanRecord {
                scan,
                truth: None,
                auvs: Vec::new(),
            });
            text.push_str(&serde_json::to_string(&record).unwrap());
            text.push('\n');
        }
        if end_after >= records {
            text.push_str(end);
            text.push('\n');
        }
        journal(name, &text)
    }

    /// An End is checked against the records: one that names the run's last scan after
    /// the records it says came before it is taken (the last records may follow it); one
    /// that claims records the journal does not hold before it, names another scan than
    /// the run's last, or comes twice is refused naming its line.
    #[test]
    fn a_forged_end_is_refused_naming_its_line() {
        let end = |scan: u64, journaled: u64| {
            serde_json::to_string(&Entry::End { scan, journaled }).unwrap()
        };
        // Heard after the record of scan 9; scan 10's released after it.
        let ok = with_end("end-ok", 10, 9, &end(10, 9));
        let resumed = read(&ok, &head(), 10).unwrap().unwrap();
        assert!(resumed.ended);
        assert_eq!(resumed.records.len(), 10);
        // Line 1 the head, lines 2..=4 the records of scans 1..=3, line 5 the End.
        for (name, line, forged, problem) in [
            ("end-early", 5, end(10, 9), "after the record of scan 9"),
            ("end-scan", 5, end(12, 3), "at scan 12 in a run of 10 scans"),
        ] {
            let file = with_end(name, 6, 3, &forged);
            let e = read(&file, &head(), 10).unwrap_err().to_string();
            assert!(
                e.contains(&format!("recorder.journal line {line}: ")) && e.contains(problem),
                "{name}: {e}"
            );
            let _ = std::fs::remove_dir_all(file.parent().unwrap());
        }
        // After the record of scan 3, naming none (or an earlier one): not where the
        // recorder writes its End.
        for (name, journaled) in [("end-none", 0), ("end-before", 2)] {
            let file = with_end(name, 6, 3, &end(10, journaled));
            let e = read(&file, &head(), 10).unwrap_err().to_string();
            assert!(
                e.contains("line 5: ") && e.contains("reach scan 3"),
                "{name}: {e}"
            );
            let _ = std::fs::remove_dir_all(file.parent().unwrap());
        }
        // Before every record, claiming one.
        let first = with_end("end-first", 4, 0, &end(10, 1));
        let e = read(&first, &head(), 10).unwrap_err().to_string();
        assert!(e.contains("line 2: ") && e.contains("reach scan 0"), "{e}");
        let twice = journal(
            "end-twice",
            &format!(
                "{{\"run\":\"r\",\"seed\":3}}\n{}\n{}\n",
                end(10, 0),
                end(10, 0)
            ),
        );
        let e = read(&twice, &head(), 10).unwrap_err().to_string();
        assert!(e.contains("line 3: a second end"), "{e}");
        for f in [ok, first, twice] {
            let _ = std::fs::remove_dir_all(f.parent().unwrap());
        }
    }

    /// A record line twice (or one out of order) is refused naming its line: taken, the
    /// recorder would count the duplicate as a scan released (`is_complete` counts records)
    /// and write the run one scan short, with a row twice.
    #[test]
    fn a_repeated_record_is_refused_naming_its_line() {
        let record = |scan| {
            serde_json::to_string(&Entry::Record(ScanRecord {
                scan,
                truth: None,
                auvs: Vec::new(),
            }))
            .unwrap()
        };
        for (name, scans, problem) in [
            (
                "record-twice",
                [1, 2, 2],
                "a record of scan 2 (after scan 2)",
            ),
            (
                "record-back",
                [1, 3, 2],
                "a record of scan 2 (after scan 3)",
            ),
        ] {
            let mut text = "{\"run\":\"r\",\"seed\":3}\n".to_owned();
            for scan in scans {
                text.push_str(&record(scan));
                text.push('\n');
            }
            let file = journal(name, &text);
            let e = read(&file, &head(), 10).unwrap_err().to_string();
            assert!(e.contains("line 4: ") && e.contains(problem), "{name}: {e}");
            let _ = std::fs::remove_dir_all(file.parent().unwrap());
        }
        // CRLF line ends read as LF ones (JSON whitespace).
        let crlf = journal(
            "record-crlf",
            &format!("{{\"run\":\"r\",\"seed\":3}}\r\n{}\r\n", record(1)),
        );
        assert_eq!(read(&crlf, &head(), 10).unwrap().unwrap().records.len(), 1);
        let _ = std::fs::remove_dir_all(crlf.parent().unwrap());
    }

    #[test]
    fn a_torn_first_line_is_an_empty_journal_and_another_runs_is_refused() {
        let torn = journal("torn", "{\"run\":\"r\",\"se");
        assert!(read(&torn, &head(), 10).unwrap().is_none());
        let other = journal("other", "{\"run\":\"q\",\"seed\":3}\n");
        let e = read(&other, &head(), 10).unwrap_err().to_string();
        assert!(e.contains("run q seed 3"), "{e}");
        let ours = journal("ours", "{\"run\":\"r\",\"seed\":3}\n");
        assert!(read(&ours, &head(), 10).unwrap().is_some());
        for f in [torn, other, ours] {
            let _ = std::fs::remove_dir_all(f.parent().unwrap());
        }
    }
}
