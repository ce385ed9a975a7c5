//! Jobs as the operator sees them: list, get with history, reorder (cancel is in
//! [`super::lifecycle`], since it changes states).

use super::{Page, Paged, Result, Service};
use crate::queue::{HistoryEntry, Job, JobFilter, JobState};

impl Service {
    /// Jobs newest first, optionally of one state.
    pub async fn job_list(&self, state: Option<JobState>, page: Page) -> Result<Paged<Job>> {
        let rows = self
            .queue
            .page(JobFilter {
                state,
                before: page.before,
                limit: page.limit + 1,
            })
            .await?;
        Ok(Paged::from_fetched(rows, page.limit, |j| j.id))
    }

    pub async fn job_get(&self, id: i64) -> Result<(Job, Vec<HistoryEntry>)> {
        let job = self.queue.get(id).await?;
        let history = self.queue.history(id).await?;
        Ok((job, history))
    }

    /// New priority and/or a place just before another queued job.
    pub async fn job_reorder(
        &self,
        id: i64,
        priority: Option<i64>,
        before: Option<i64>,
    ) -> Result<Job> {
        Ok(self.queue.reorder(id, priority, before).await?)
    }

    /// The processes that run jobs on this database (this serve and every `gonio worker`)
    /// heard from within the last hour, with the jobs each holds now: a page of `limit` in
    /// the order of their ids, after the id `after`, and the cursor of the next page.
    pub async fn workers_list(
        &self,
        limit: usize,
        after: Option<&str>,
    ) -> Result<(Vec<crate::queue::WorkerInfo>, Option<String>)> {
        let all = self.queue().workers(3_600_000).await?;
        Ok(page_by_id(all, limit, after, |w| &w.id))
    }
}

/// The items whose id sorts after `after` (all without it), in id order, at most `limit`, and
/// the id to continue after when more are left. A cursor that names an item gone meanwhile
/// still works: it is a position in the order, not a look-up.
fn page_by_id<T>(
    mut items: Vec<T>,
    limit: usize,
    after: Option<&str>,
    id: impl Fn(&T) -> &str,
) -> (Vec<T>, Option<String>) {
    items.sort_by(|a, b| id(a).cmp(id(b)));
    let mut page: Vec<T> = items
        .into_iter()
        .filter(|t| after.is_none_or(|a| id(t) > a))
        .take(limit.saturating_add(1))
        .collect();
    let next = if page.len() > limit {
        page.truncate(limit);
        page.last().map(|t| id(t).to_string())
    } else {
        None
    };
    (page, next)
}

#[cfg(test)]
mod tests {
    use super::page_by_id;

    #[test]
    fn pages_by_id_cover_the_list_once_in_order() {
        let ids = ["h:9:1", "h:10:1", "a:1:5", "z:2:2", "h:9:0"];
        let items: Vec<String> = ids.iter().map(|s| s.to_string()).collect();
        let mut sorted = items.clone();
        sorted.sort();
        for limit in 1..=6 {
            let (mut walked, mut after) = (Vec::new(), None::<String>);
            loop {
                let (page, next) = page_by_id(items.clone(), limit, after.as_deref(), |s| s);
                assert!(page.len() <= limit);
                walked.extend(page);
                match next {
                    Some(n) => after = Some(n),
                    None => break,
                }
            }
            assert_eq!(walked, sorted, "limit {limit}");
        }
        // A cursor whose item is gone still continues after its place in the order.
        let (page, next) = page_by_id(items, 2, Some("h:0"), |s| s);
        assert_eq!(page, vec!["h:10:1".to_string(), "h:9:0".to_string()]);
        assert_eq!(next.as_deref(), Some("h:9:0"));
    }
}
