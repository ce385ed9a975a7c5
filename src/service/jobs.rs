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
    /// heard from within the last hour, with the jobs each holds now.
    pub async fn workers_list(&self) -> Result<Vec<crate::queue::WorkerInfo>> {
        Ok(self.queue().workers(3_600_000).await?)
    }
}
